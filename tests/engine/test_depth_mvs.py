"""Plane-sweep MVS against exact ray-cast scenes: accuracy, near surfaces, consistency check, floor."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import AnalyticScene, Box, default_room, orbit_trajectory
from scarf_service.engine.depth.base import DepthModel
from scarf_service.engine.depth.mvs import (
    CONFIDENCE_FLOOR,
    DISPARITY_PRECISION_PX,
    MAX_DEPTH_SIGMA_REL,
    MVSDepth,
    consistency_counts,
    consistency_filter,
    log_depth_parallax,
    select_neighbours,
)
from scarf_service.errors import ConfigError, InvalidInputError

pytestmark = pytest.mark.slow  # the MVS model on an analytic scene

W, H = 224, 168
K1 = np.array([[180.0, 0, (W - 1) / 2], [0, 180.0, (H - 1) / 2], [0, 0, 1]])


@pytest.fixture(scope="module")
def scene_batch() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    scene = default_room(0)
    poses = orbit_trajectory(6, arc_deg=60.0)
    renders = [scene.render(K1, W, H, T) for T in poses]
    images = np.stack([r[0] for r in renders])
    gt = np.stack([r[1] for r in renders])
    return images, np.stack([K1] * 6), poses, gt


@pytest.fixture(scope="module")
def room_prediction(scene_batch):
    images, K, poses, _ = scene_batch
    return MVSDepth().predict(images, K, poses)


@pytest.mark.slow
def test_mvs_accuracy_on_analytic_scene(scene_batch, room_prediction) -> None:
    gt = scene_batch[3]
    pred = room_prediction
    assert isinstance(MVSDepth(), DepthModel)
    assert pred.depth.shape == (6, H, W) and pred.confidence.shape == (6, H, W)
    assert pred.depth.dtype == np.float32 and pred.confidence.dtype == np.float32
    c = pred.confidence
    assert (c >= 0).all() and (c <= 1).all()
    assert ((c > 0) == (pred.depth > 0)).all()
    assert pred.diagnostics["valid_fraction"] > 0.5
    valid = c > 0
    rel_all = np.abs(pred.depth - gt)[valid] / gt[valid]
    assert np.mean(rel_all <= 0.02) > 0.85  # what survives the consistency check is mostly right
    sel = c > np.percentile(c[valid], 25)
    rel = np.abs(pred.depth - gt)[sel] / gt[sel]
    assert np.median(rel) <= 0.03  # the target
    assert np.mean(rel < 0.05) > 0.9
    # confidence ranks errors: the kept pixels are better than the dropped ones
    dropped = valid & ~sel
    assert np.mean(rel <= 0.02) > np.mean(np.abs(pred.depth - gt)[dropped] / gt[dropped] <= 0.02)
    # the range derived from the poses contains the scene
    lo, hi = pred.diagnostics["depth_range"][0]
    assert lo < gt[0][gt[0] > 0].min() and hi > gt[0].max()


@pytest.mark.slow
def test_diagnostics_say_what_was_cut(room_prediction) -> None:
    d = room_prediction.diagnostics
    assert len(d["depth_range"]) == 6 and all(0 < lo < hi for lo, hi in d["depth_range"])
    assert len(d["floor_removed"]) == 6 and len(d["consistency_removed"]) == 6
    assert d["confidence_floor"] == CONFIDENCE_FLOOR and d["consistency_views"] == 2
    assert d["consistency_removed_fraction"] > 0  # some matches are always inconsistent
    assert len(d["parallax_removed"]) == 6
    # every matched pixel is either cut by the floor, by the parallax limit, by the check, or kept
    total = (d["floor_removed_fraction"] + d["parallax_removed_fraction"] + d["consistency_removed_fraction"]
             + d["valid_fraction"])
    assert total == pytest.approx(d["matched_fraction"], abs=1e-6)
    assert np.mean(d["consistency_removed"]) == pytest.approx(d["consistency_removed_fraction"], abs=1e-6)
    assert all(set(cs) <= set(nb) for cs, nb in zip(d["coarse_neighbours"], d["neighbours"], strict=True))


@pytest.mark.slow
def test_near_surface_is_recovered_where_the_old_range_missed_it() -> None:
    """A textured wall 0.2 m in front of a camera that moves 0.15 m, plus one view 0.8 m to the side (the
    widest baseline, which set the old near plane)."""
    scene = AnalyticScene(boxes=[Box((-3.0, -3.0, 0.2), (3.0, 3.0, 1.0))], seed=3,
                          texture_scales=(0.04, 0.01, 0.004))
    poses = np.stack([np.eye(4)] * 5)
    poses[:, 0, 3] = [0.0, 0.05, 0.10, 0.15, 0.8]
    renders = [scene.render(K1, W, H, T) for T in poses]
    images = np.stack([r[0] for r in renders])
    gt = np.stack([r[1] for r in renders])
    K = np.stack([K1] * 5)
    pred = MVSDepth().predict(images, K, poses)
    # the old range: the two widest neighbours, near = f b_median / (0.5 w)
    b_old = np.median(np.sort(np.abs(poses[:, 0, 3] - poses[1, 0, 3]))[-2:])
    old_near = 180.0 * b_old / (0.5 * W)
    assert old_near > 0.5  # the wall at 0.2 m was outside the old sweep
    assert pred.diagnostics["depth_range"][1][0] < 0.2
    for i in (1, 2):
        ok = pred.depth[i] > 0
        assert ok.mean() > 0.5
        rel = np.abs(pred.depth[i][ok] - gt[i][ok]) / gt[i][ok]
        assert np.median(rel) < 0.01 and np.mean(rel <= 0.03) > 0.95
    old = MVSDepth(min_depth=old_near, num_depths=32, refine_levels=0).predict(images[:3], K[:3], poses[:3])
    ok = old.depth[1] > 0
    assert np.mean(np.abs(old.depth[1][ok] - gt[1][ok]) / gt[1][ok] <= 0.03) * ok.mean() < 0.05


def test_consistency_check_removes_a_corrupted_view(scene_batch) -> None:
    _, K, poses, gt = scene_batch
    agree, checkable = consistency_counts(gt, K, poses)
    assert (agree <= checkable).all()
    keep, share = consistency_filter(gt, K, poses, 2)
    assert keep.mean() > 0.9 and share[keep].min() > 0 and share.max() <= 1  # exact depth: consistent
    bad = gt.copy()
    bad[2, 40:120, 60:160] *= 1.08  # one view 8 % too far in a block
    keep, _ = consistency_filter(bad, K, poses, 2)
    assert keep[2, 40:120, 60:160].mean() < 0.05
    assert keep[2, :, 170:].mean() > 0.9  # the rest of that view stays
    others = np.delete(np.arange(6), 2)
    assert keep[others].mean() > 0.85  # the other views still find 2 agreeing views


def test_occluder_does_not_remove_occluded_pixels() -> None:
    """Three views of a wall; a box in front of the wall hides part of it from view 1 only. Pixels of view 0
    on the hidden wall are confirmed by view 2 alone: view 1's nearer depth there is occlusion, not
    disagreement, so they stay (with the agreement share 1). A view that sees *farther* than the point
    (free space where the point should be) disagrees and removes it."""
    scene = AnalyticScene(boxes=[Box((-4.0, -4.0, 2.0), (4.0, 4.0, 3.0)), Box((0.35, -0.3, 1.2), (0.75, 0.3, 1.6))],
                          seed=5)
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [-0.6, 0.6, -0.3]
    gt = np.stack([scene.render(K1, W, H, T)[1] for T in poses])
    K = np.stack([K1] * 3)
    agree, checkable = consistency_counts(gt, K, poses)
    keep, share = consistency_filter(gt, K, poses, 2)
    # view 0's wall pixels that view 1 cannot see (its depth there is the box, much nearer)
    v, u = np.mgrid[0:H, 0:W]
    X = np.stack([(u - K1[0, 2]) / K1[0, 0], (v - K1[1, 2]) / K1[1, 1], np.ones((H, W))], -1) * gt[0][..., None]
    X1 = X + (poses[0, :3, 3] - poses[1, :3, 3])  # same orientation: view 1's frame
    u1 = np.round(K1[0, 0] * X1[..., 0] / X1[..., 2] + K1[0, 2]).astype(int)
    v1 = np.round(K1[1, 1] * X1[..., 1] / X1[..., 2] + K1[1, 2]).astype(int)
    inside = (u1 >= 1) & (u1 < W - 1) & (v1 >= 1) & (v1 < H - 1)
    d1 = np.where(inside, gt[1][v1.clip(0, H - 1), u1.clip(0, W - 1)], 0.0)
    hidden = (gt[0] > 1.99) & inside & (d1 < 1.5) & (agree[0] == 1) & (checkable[0] == 1)
    assert hidden.sum() > 200
    assert keep[0][hidden].all() and (share[0][hidden] == 1).all()
    # the same depth maps with view 1's box pushed behind the wall: now view 1 disagrees there
    far = gt.copy()
    far[1][gt[1] < 1.99] = 2.8
    keep_far, _ = consistency_filter(far, K, poses, 2)
    assert keep_far[0][hidden].mean() < 0.05


@pytest.mark.slow
def test_confidence_floor_zeroes_low_confidence(scene_batch) -> None:
    images, K, poses, _ = scene_batch
    # the floor alone (it reads the matching confidence; the parallax scaling comes after it)
    raw = MVSDepth(num_depths=32, refine_levels=1, consistency_views=0, confidence_floor=0.0,
                   max_depth_sigma_rel=0.0).predict(images[:3], K[:3], poses[:3])
    floored = MVSDepth(num_depths=32, refine_levels=1, consistency_views=0, confidence_floor=0.5,
                       max_depth_sigma_rel=0.0).predict(images[:3], K[:3], poses[:3])
    c0 = raw.confidence
    low = (c0 > 0) & (c0 < 0.5)
    assert low.any() and (c0 >= 0.5).any()
    np.testing.assert_array_equal(floored.confidence, np.where(c0 >= 0.5, c0, 0.0))
    assert (floored.depth[low] == 0).all()
    assert floored.diagnostics["floor_removed_fraction"] == pytest.approx(low.mean())
    assert raw.diagnostics["floor_removed_fraction"] == 0 and raw.diagnostics["consistency_removed_fraction"] == 0
    with pytest.raises(ConfigError):
        MVSDepth(confidence_floor=1.5)


@pytest.mark.slow
def test_mvs_scales_with_pose_units(scene_batch) -> None:
    images, K, poses, _ = scene_batch
    a = MVSDepth(num_depths=32).predict(images[:3], K[:3], poses[:3])
    p10 = poses[:3].copy()
    p10[:, :3, 3] *= 10.0
    b = MVSDepth(num_depths=32).predict(images[:3], K[:3], p10)
    both = (a.depth > 0) & (b.depth > 0)
    assert np.mean((a.depth > 0) != (b.depth > 0)) < 1e-3  # float32 ties at a threshold may flip a pixel
    np.testing.assert_allclose(b.depth[both], 10.0 * a.depth[both], rtol=1e-3, atol=1e-4)


def test_mvs_needs_poses_and_parallax(scene_batch) -> None:
    images, K, poses, _ = scene_batch
    with pytest.raises(InvalidInputError, match="needs camera poses"):
        MVSDepth().predict(images, K, None)
    static = MVSDepth(num_depths=8).predict(images[:2], K[:2], np.stack([poses[0]] * 2))
    assert (static.depth == 0).all() and (static.confidence == 0).all()
    assert "warning" in static.diagnostics
    with pytest.raises(ConfigError):
        MVSDepth(window=4)
    with pytest.raises(ConfigError):
        MVSDepth(min_depth=2.0, max_depth=1.0)
    with pytest.raises(ConfigError):
        MVSDepth(refine_levels=1, refine_depths=2)


def test_neighbour_selection_and_explicit_range(scene_batch) -> None:
    _, _, poses, _ = scene_batch
    line = np.stack([np.eye(4)] * 6)
    line[:, 0, 3] = [0.0, 0.1, 0.2, 0.3, 0.0, 0.05]
    line[5, :3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # looks sideways
    # frame 4 duplicates frame 0 (no parallax); the sideways frame only fills up; nearest to widest
    assert select_neighbours(line, 2) == [[1, 3], [0, 3], [3, 4], [2, 4], [1, 3], [0, 1]]
    assert select_neighbours(line, 3)[0] == [1, 2, 3]
    assert select_neighbours(line, 5)[0] == [5, 1, 2, 3]
    # neighbours below MIN_BASELINE_RATIO of the widest are not preferred: they only fill up
    far = line.copy()
    far[3, 0, 3] = 3.0
    assert select_neighbours(far, 1)[0] == [3]
    assert select_neighbours(far, 2)[0] == [1, 3]
    for i, nb in enumerate(select_neighbours(poses, 3)):
        assert len(nb) == 3 and i not in nb
    m = MVSDepth(min_depth=0.5, max_depth=8.0)
    assert m.depth_range(K1, W, [0.1, 0.2]) == (0.5, 8.0)
    lo, hi = MVSDepth().depth_range(K1, W, [0.05, 0.2])
    assert lo == pytest.approx(180 * 0.05 / (0.75 * W)) and hi == pytest.approx(min(180 * 0.2 / 0.5, 20.0))


def test_box_filter_matches_avg_pool() -> None:
    import torch
    from torch.nn import functional as F  # noqa: N812

    x = torch.rand(2, 3, 17, 23, dtype=torch.float64)
    for win in (1, 3, 5, 9, 25):
        ref = F.avg_pool2d(x, win, 1, win // 2, count_include_pad=False) if win < 17 else None
        out = MVSDepth(window=win)._box(x)
        assert out.shape == x.shape
        if ref is not None:
            torch.testing.assert_close(out, ref)
        else:  # window larger than the image: every pixel averages its whole clipped neighbourhood
            torch.testing.assert_close(out[..., 8, 11], x.mean(dim=(-2, -1)))


def test_log_depth_parallax_is_focal_times_baseline_over_depth() -> None:
    """A source camera moved b sideways: the centre pixel of a plane at depth z shifts by f b / z pixels per
    unit of log-depth; twice the depth halves it, a longer baseline among the sources wins, and a source that
    does not see the point does not count."""
    import torch

    T_src_ref = np.eye(4)
    T_src_ref[0, 3] = -0.1  # the source sits 0.1 m to the right (+x) of the reference
    wide = np.eye(4)
    wide[0, 3] = -0.3
    behind = np.eye(4)
    behind[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # looks backwards: sees nothing of the plane
    behind[0, 3] = -5.0
    c = (H // 2, W // 2)
    for z in (1.0, 2.0):
        depth = torch.full((H, W), z)
        par = log_depth_parallax(depth, K1, [K1], [T_src_ref]).numpy()
        assert par.shape == (H, W) and par.dtype == np.float32
        assert par[c] == pytest.approx(180.0 * 0.1 / z, rel=1e-3)
        both = log_depth_parallax(depth, K1, [K1, K1, K1], [T_src_ref, wide, behind]).numpy()
        assert both[c] == pytest.approx(180.0 * 0.3 / z, rel=1e-3)
        assert (log_depth_parallax(depth, K1, [K1], [behind]).numpy() == 0).all()
    assert (log_depth_parallax(torch.zeros(H, W), K1, [K1], [T_src_ref]).numpy() == 0).all()


@pytest.mark.slow
def test_far_surface_behind_short_baselines_is_marked_not_kept() -> None:
    """A textured near box (1 m, left half) before a textured far wall (25 m), five frames 0.2 m apart in all:
    at 25 m the widest pair shifts a 1 % depth change by ~0.014 px, so the far wall's depth cannot be checked
    at 2 %. The parallax limit drops it (its expected error is far above ``MAX_DEPTH_SIGMA_REL``) and says so
    in the diagnostics, the near box keeps its depth and a confidence scaled by its parallax; without the
    limit the far pixels that survive are much worse than the near ones."""
    boxes = [Box((-3.0, -3.0, 1.0), (0.0, 3.0, 1.5)), Box((-80.0, -80.0, 25.0), (80.0, 80.0, 26.0))]
    scene = AnalyticScene(boxes=boxes, seed=5, texture_scales=(0.3, 0.08, 0.02))
    poses = np.stack([np.eye(4)] * 5)
    poses[:, 0, 3] = [0.0, 0.05, 0.1, 0.15, 0.2]
    renders = [scene.render(K1, W, H, T) for T in poses]
    images = np.stack([r[0] for r in renders])
    gt = np.stack([r[1] for r in renders])
    K = np.stack([K1] * 5)
    far, near = gt > 20.0, gt < 2.0
    assert far[2].mean() > 0.3 and near[2].mean() > 0.3
    pred = MVSDepth(max_depth=60.0).predict(images, K, poses)
    assert pred.diagnostics["max_depth_sigma_rel"] == MAX_DEPTH_SIGMA_REL
    assert pred.diagnostics["parallax_removed_fraction"] > 0.01  # the far matches it removed
    kept = pred.depth > 0
    assert kept[far].mean() < 0.01  # the far wall is not claimed
    assert kept[near].mean() > 0.4
    rel = np.abs(pred.depth - gt) / gt
    assert np.median(rel[kept & near]) < 0.02
    # the middle frame's widest neighbour is 0.1 m away: at the box (z >= 1 m) its parallax is at most
    # f b / z = 18 px, so its confidence is at most CONSISTENCY_REL_TOL * 18 / DISPARITY_PRECISION_PX (< 1)
    bound = 0.02 * 180.0 * 0.1 / DISPARITY_PRECISION_PX
    assert bound < 1 and pred.confidence[2][kept[2] & near[2]].max() <= 1.05 * bound  # depths a bit under 1 m
    off = MVSDepth(max_depth=60.0, max_depth_sigma_rel=0.0).predict(images, K, poses)
    assert off.diagnostics["parallax_removed_fraction"] == 0.0
    k_off = off.depth > 0
    rel_off = np.abs(off.depth - gt) / gt
    if (k_off & far).sum() > 50:  # what the consistency check lets through on the far wall is not 2 %-right
        assert np.mean(rel_off[k_off & far] <= 0.02) < np.mean(rel_off[k_off & near] <= 0.02)
    with pytest.raises(ConfigError):
        MVSDepth(max_depth_sigma_rel=-0.1)
