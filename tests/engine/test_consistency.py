"""Cross-view depth consistency: depth transfer, the adaptive confidence filter that reads its input, and dense
geometric correspondences that give frames on texture-less surfaces a scale."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.config import MapConfig
from scarf_service.engine.consistency import dense_correspondences, neighbour_transfers, transfer_depth
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.filtering import filter_depth
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap, submap_summary
from scarf_service.engine.types import Frame

W, H = 160, 120
K1 = np.array([[130.0, 0, (W - 1) / 2], [0, 130.0, (H - 1) / 2], [0, 0, 1]])
SCALE_ERR = np.array([1.0, 1.05, 0.96, 1.0, 1.07, 0.94])


@pytest.fixture(scope="module")
def views() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(images (6, H, W, 3), exact depth (6, H, W), K (6, 3, 3), T_world_cam (6, 4, 4)) of the analytic room."""
    scene = default_room(seed=4)
    T = np.stack(orbit_trajectory(6, radius=1.0, arc_deg=30.0))
    rendered = [scene.render(K1, W, H, t) for t in T]
    return (np.stack([r[0] for r in rendered]), np.stack([r[1] for r in rendered]).astype(np.float32),
            np.repeat(K1[None], 6, axis=0), T)


def test_transfer_measures_the_scale_ratio_of_two_frames(views: tuple) -> None:
    _, depth, K, T = views
    d = depth * SCALE_ERR[:, None, None].astype(np.float32)
    t = transfer_depth(d, d > 0, K, T, 1, 2, stride=2)
    assert len(t) > 500
    # frame 1's points carry its scale error into frame 2's camera: the median log ratio is the ratio of the errors
    assert np.median(t.rho) == pytest.approx(np.log(SCALE_ERR[1] / SCALE_ERR[2]), abs=0.01)
    assert np.percentile(t.deviation(), 90) < 0.02  # exact depth up to the nearest-pixel lookup
    both_ways = neighbour_transfers(d, d > 0, K, T)
    assert [(x.i, x.j) for x in both_ways[:4]] == [(0, 1), (1, 0), (1, 2), (2, 1)] and len(both_ways) == 10


def _corrupt(depth: np.ndarray, share: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth with per-frame scale errors and ``share`` of the pixels pushed 30 % away (gross errors)."""
    rng = np.random.default_rng(seed)
    bad = (rng.random(depth.shape) < share) & (depth > 0)
    d = depth * SCALE_ERR[:, None, None] * np.where(bad, 1.3, 1.0)
    return d.astype(np.float32), bad


def test_adaptive_filter_cuts_what_an_informative_confidence_flags(views: tuple) -> None:
    _, depth, K, T = views
    d, bad = _corrupt(depth, 0.05, seed=1)
    rng = np.random.default_rng(2)
    conf = np.where(bad, rng.uniform(0.05, 0.3, d.shape), rng.uniform(0.5, 1.0, d.shape)).astype(np.float32)
    report: dict = {}
    valid = filter_depth(d, conf, percentile=None, K=K, T_world_cam=T, report=report)
    assert report["mode"] == "adaptive" and report["cut_percentile"] >= 3.0
    assert valid[bad].mean() < 0.1  # the flagged bad pixels are gone ...
    assert valid[~bad & (d > 0)].mean() > 0.9  # ... and the good ones stay
    assert 0.04 < report["cut_share"] < 0.15
    # the paper's fixed 25th percentile drops a fifth of the good pixels on the same input
    fixed = filter_depth(d, conf, percentile=25.0)
    assert fixed[~bad & (d > 0)].mean() < 0.85


@pytest.mark.parametrize("kind", ["random", "constant", "nearly-uniform"])
def test_adaptive_filter_keeps_good_pixels_when_the_confidence_says_nothing(views: tuple, kind: str) -> None:
    _, depth, K, T = views
    d, bad = _corrupt(depth, 0.05, seed=3)
    rng = np.random.default_rng(4)
    conf = {"random": rng.uniform(0.0, 1.0, d.shape), "constant": np.ones(d.shape),
            "nearly-uniform": rng.uniform(0.9, 1.0, d.shape)}[kind]
    conf = np.where(d > 0, conf, 0.0).astype(np.float32)
    report: dict = {}
    valid = filter_depth(d, conf, percentile=None, K=K, T_world_cam=T, report=report)
    assert report["cut_share"] < 0.03, report  # no good pixel is dropped at random
    assert valid[~bad & (d > 0)].mean() > 0.97


def test_dense_correspondences_land_on_the_same_surface_point(views: tuple) -> None:
    _, depth, K, T = views
    out = dense_correspondences(depth, depth > 0, K, T, [(0, 1), (3, 5)], max_per_pair=200)
    assert [(i, j) for i, j, _, _ in out] == [(0, 1), (3, 5)]
    for i, j, uv_i, uv_j in out:
        assert len(uv_i) == 200
        # back-project both pixels with the exact depth: the same world point within a pixel's footprint
        def world(f: int, uv: np.ndarray) -> np.ndarray:
            z = depth[f][uv[:, 1].astype(int), uv[:, 0].astype(int)]
            X = np.stack([(uv[:, 0] - K1[0, 2]) / K1[0, 0] * z, (uv[:, 1] - K1[1, 2]) / K1[1, 1] * z, z], 1)
            return X @ T[f, :3, :3].T + T[f, :3, 3]
        gap = np.linalg.norm(world(i, uv_i) - world(j, uv_j), axis=1) / depth[i][uv_i[:, 1].astype(int),
                                                                                 uv_i[:, 0].astype(int)]
        assert np.median(gap) < 0.01


def test_texture_less_frames_get_their_scale_from_dense_correspondences(views: tuple) -> None:
    """Flat grey images: SIFT finds nothing, so only the depth can tie the frames together."""
    _, depth, _, T = views
    flat = np.full((H, W, 3), 128, np.uint8)
    frames = [Frame(keyframe_id=f"kf{i}", timestamp=0.5 * i, image=flat, K=K1, T_world_cam=T[i],
                    depth=(depth[i] * SCALE_ERR[i]).astype(np.float32)) for i in range(6)]
    cfg = MapConfig(processing_resolution=168)
    sm = build_submap("sm0", frames, cfg, UploadedDepth(), SiftMatcher())
    fo = sm.diagnostics["frame_opt"]
    assert fo["frame_matches"]["sparse"] == [0] * 6 and min(fo["frame_matches"]["dense"]) > 100
    assert all(fo["solved"])
    corrected = sm.frame_scales * SCALE_ERR
    np.testing.assert_allclose(corrected / np.exp(np.mean(np.log(corrected))), 1.0, atol=0.01)
    without = build_submap("sm0", frames, cfg.model_copy(update={"dense_correspondences": False}), UploadedDepth(),
                           SiftMatcher())
    assert not any(without.diagnostics["frame_opt"]["solved"])  # no texture, no sparse match: nothing solved
    summary = submap_summary(sm)
    assert summary["frames_solved"] == [True] * 6 and summary["confidence_filter"] == "adaptive"


def test_adaptive_filter_cuts_noisy_depth_that_the_confidence_ranks(views: tuple) -> None:
    """Heteroscedastic depth noise with a confidence that ranks it: the noisiest pixels go, the rest stays."""
    _, depth, K, T = views
    rng = np.random.default_rng(5)
    sigma = np.where(rng.random(depth.shape) < 0.3, 0.03, 0.003)  # 30 % of the pixels ten times noisier
    d = (depth * SCALE_ERR[:, None, None] * (1 + sigma * rng.standard_normal(depth.shape))).astype(np.float32)
    conf = np.where(depth > 0, np.exp(-sigma / 0.01) * rng.uniform(0.8, 1.0, depth.shape), 0).astype(np.float32)
    report: dict = {}
    valid = filter_depth(d, conf, percentile=None, K=K, T_world_cam=T, report=report)
    noisy = (sigma > 0.01) & (depth > 0)
    assert valid[noisy].mean() < 0.2 and valid[~noisy & (depth > 0)].mean() > 0.95, report


def test_speckles_are_isolated_gross_errors_not_surfaces_or_edges(views: tuple) -> None:
    """Scattered gross errors (the confidence says nothing about them) are found; a room's surfaces and depth
    edges are not speckles."""
    from scarf_service.engine.filtering import speckles

    _, depth, K, T = views
    rng = np.random.default_rng(6)
    out = (rng.random(depth.shape) < 0.03) & (depth > 0)
    d = np.where(out, depth * np.exp(rng.choice([-1.0, 1.0], depth.shape) * rng.uniform(0.15, 0.7, depth.shape)),
                 depth).astype(np.float32)
    sp = speckles(d, d > 0)
    assert sp[out].mean() > 0.9
    assert sp[~out & (depth > 0)].mean() < 0.005
    assert not speckles(depth, depth > 0).any()  # exact depth of the room, edges and all: none
    conf = np.where(d > 0, 1.0, 0.0).astype(np.float32)
    report: dict = {}
    kept = filter_depth(d, conf, percentile=None, K=K, T_world_cam=T, report=report, drop_speckles=True)
    assert kept[out].mean() < 0.1 and report["speckles"] == int(sp.sum())
