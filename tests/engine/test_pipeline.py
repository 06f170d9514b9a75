"""The submap pipeline (method steps 3-7) end to end on exact analytic frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.config import MapConfig
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap, needs_rebuild, relative_pose_change, stored_prediction
from scarf_service.engine.types import Frame
from scarf_service.errors import InvalidInputError

W, H = 320, 240
K = np.array([[260.0, 0, (W - 1) / 2], [0, 260.0, (H - 1) / 2], [0, 0, 1]])
SCALE_ERR = np.array([1.0, 1.06, 0.95, 1.0, 1.08, 0.93])


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    scene = default_room(seed=2)
    poses = orbit_trajectory(6, radius=1.0, arc_deg=40.0)
    out = []
    for i, T in enumerate(poses):
        img, depth = scene.render(K, W, H, T)
        out.append(Frame(keyframe_id=f"kf{i}", timestamp=0.5 * i, image=img, K=K, T_world_cam=T,
                         depth=(depth * SCALE_ERR[i]).astype(np.float32)))
    return out


def test_full_pipeline_recovers_frame_scales_and_fuses(frames: list[Frame]) -> None:
    scene = default_room(seed=2)
    cfg = MapConfig(processing_resolution=322)
    sm = build_submap("sm0", frames, cfg, UploadedDepth(), SiftMatcher())
    # the middle frame (index 3, error 1.0) anchors; every other frame's error is undone
    np.testing.assert_allclose(sm.frame_scales * SCALE_ERR, 1.0, atol=0.01)
    assert sm.anchor_keyframe_id == "kf3" and sm.diagnostics["frame_opt"]["reason"].startswith("ok")
    assert sm.diagnostics["fusion"]["fused_fraction"] > 0.3
    world = sm.world_points()
    assert np.median(scene.distance_to_surface(world)) < 0.01
    assert sm.pixel_index.shape[0] == 6 and sm.pixel_index.max() == len(sm.points) - 1
    assert set(sm.timings) >= {"prepare", "filter", "matching", "frame_opt", "fusion"}


def test_ablation_switches(frames: list[Frame]) -> None:
    scene = default_room(seed=2)
    off = MapConfig(processing_resolution=322, frame_scale_opt=False, point_fusion=False)
    sm = build_submap("sm0", frames, off, UploadedDepth(), SiftMatcher())
    np.testing.assert_array_equal(sm.frame_scales, 1.0)
    assert "matching" not in sm.timings and sm.diagnostics["fusion"]["fused_fraction"] == 0.0
    full = build_submap("sm0", frames, MapConfig(processing_resolution=322), UploadedDepth(), SiftMatcher())
    err_off = np.mean(scene.distance_to_surface(sm.world_points()))
    err_full = np.mean(scene.distance_to_surface(full.world_points()))
    assert err_full < 0.5 * err_off  # frame scales fix the per-frame errors the ablation keeps


def test_bad_batches_are_refused(frames: list[Frame]) -> None:
    cfg = MapConfig(processing_resolution=322)
    with pytest.raises(InvalidInputError, match="at least 2 frames"):
        build_submap("x", frames[:1], cfg, UploadedDepth(), SiftMatcher())
    bad = [Frame(**{**f.__dict__, "depth": f.depth[:-1]}) if i == 2 else f for i, f in enumerate(frames)]
    with pytest.raises(InvalidInputError, match="does not match image"):
        build_submap("x", bad, cfg, UploadedDepth(), SiftMatcher())


def test_rebuild_after_a_trajectory_update_uses_the_corrected_poses(frames: list[Frame]) -> None:
    """Built under drifted poses (baselines 5 % too long about the anchor), then built again from its own stored
    depth with the corrected poses: the points land on the surface as a submap built right from the start."""
    scene = default_room(seed=2)
    cfg = MapConfig(processing_resolution=322)
    anchor = len(frames) // 2
    t_a = frames[anchor].T_world_cam[:3, 3]
    drifted = []
    for f in frames:
        T = f.T_world_cam.copy()
        T[:3, 3] = t_a + 1.05 * (T[:3, 3] - t_a)
        drifted.append(dataclasses.replace(f, T_world_cam=T))
    T_true = np.stack([f.T_world_cam for f in frames])
    sm = build_submap("sm0", drifted, cfg, UploadedDepth(), SiftMatcher())
    assert needs_rebuild(sm, T_true, cfg)
    moved = T_true.copy()
    moved[:, :3, 3] += [0.3, 0.0, -0.2]  # a rigid move of the corrected batch is no reason to rebuild
    rigid = np.einsum("ij,njk->nik", moved[anchor] @ np.linalg.inv(sm.T_world_cam[anchor]), sm.T_world_cam)
    assert not needs_rebuild(sm, rigid, cfg)
    assert relative_pose_change(T_true, moved, anchor) == pytest.approx((0.0, 0.0), abs=1e-4)
    pred = stored_prediction(sm)
    np.testing.assert_allclose(pred.depth[sm.depth > 0] * np.repeat(sm.frame_scales, (sm.depth > 0).sum(axis=(1, 2))),
                               sm.depth[sm.depth > 0], rtol=1e-5)
    again = build_submap("sm0", frames, cfg, None, SiftMatcher(), prediction=pred)
    fresh = build_submap("sm0", frames, cfg, UploadedDepth(), SiftMatcher())
    err_drift = np.mean(scene.distance_to_surface(sm.world_points()))
    err_again = np.mean(scene.distance_to_surface(again.world_points()))
    err_fresh = np.mean(scene.distance_to_surface(fresh.world_points()))
    assert err_again < 0.7 * err_drift
    assert err_again < 1.2 * err_fresh + 1e-3


def test_dense_fallback_counts_the_matches_frame_opt_can_use(frames: list[Frame]) -> None:
    """A frame whose feature matches mostly fall on invalid depth (holes in the depth source) has too few usable
    matches even where the pose check passed many: the dense correspondences fill in for it, as for a frame on
    weak texture; with the whole depth valid the same matches need no fallback."""
    from scarf_service.engine.pipeline import match_batch, prepare_batch

    cfg = MapConfig(processing_resolution=322)
    batch = prepare_batch(frames, cfg.processing_resolution)
    assert batch.depth is not None
    depth = batch.depth
    full = depth > 0
    band = full.copy()
    band[:, :, depth.shape[2] // 6:] = False  # depth only in the left sixth of every frame
    sparse_only = cfg.model_copy(update={"dense_correspondences": False})
    matches, _ = match_batch(batch, depth, band, SiftMatcher(), sparse_only)
    verified = np.zeros(len(frames), int)
    for p in matches:
        verified[[p.i, p.j]] += len(p.uv_i)
    assert verified.min() >= cfg.dense_min_sparse  # the pose check alone passes enough of them
    _, with_holes = match_batch(batch, depth, band, SiftMatcher(), cfg)
    _, whole = match_batch(batch, depth, full, SiftMatcher(), cfg)
    assert with_holes["dense_pairs"] > 0 and with_holes["dense"] > 0
    assert whole["dense_pairs"] == 0
