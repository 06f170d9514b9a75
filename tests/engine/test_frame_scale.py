"""Frame-level scale optimization (method step 5) on the analytic room with exact ground truth.

Matches are exact (back-projected with the true depth, projected into the other frame, visibility
checked); each frame's depth is then scaled by (1 + e_i), e_i in [-0.1, 0.1]: the solved s_i must undo it.
"""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.bench.frame_scale_variants import frame_scale_options
from scarf_service.bench.stages import SyntheticSubmap, exact_matches, synthetic_submap
from scarf_service.engine.frame_scale import FrameScaleOptions, PairMatches, optimize_frame_scales
from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.se3 import make_pose, quat_to_rotmat

W, H = 160, 120


@pytest.fixture(scope="module")
def orbit() -> SyntheticSubmap:
    return synthetic_submap(6, W, H, trajectory="orbit", matches_per_pair=150, seed=0)


@pytest.fixture(scope="module")
def orbit_outliers() -> SyntheticSubmap:
    return synthetic_submap(6, W, H, trajectory="orbit", matches_per_pair=150, outlier_fraction=0.2, seed=0)


@pytest.fixture(scope="module")
def line() -> SyntheticSubmap:
    return synthetic_submap(6, W, H, trajectory="line", baseline=0.1, matches_per_pair=150, seed=1)


def scale_errors(seed: int, n: int = 6) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.1, 0.1, n)


def perturbed(sm: SyntheticSubmap, e: np.ndarray) -> np.ndarray:
    return (sm.depth * (1.0 + e)[:, None, None]).astype(np.float32)


def test_exact_matches_are_correct(orbit: SyntheticSubmap) -> None:
    """The fixture itself: matched pixels see the same world point (within the depth lookup)."""
    assert len(orbit.pairs) == 15 and all(len(p.uv_i) == 150 for p in orbit.pairs)
    p = orbit.pairs[-1]
    res = optimize_frame_scales(orbit.depth, orbit.depth > 0, orbit.K, orbit.T_world_cam, [p],
                                FrameScaleOptions(min_frames=2))
    assert res.residual_before["world_m_median"] < 2e-3


@pytest.mark.parametrize("formulation", ["relative", "world3d", "logdepth"])
def test_recovers_scales_with_correct_matches(orbit: SyntheticSubmap, formulation: str) -> None:
    e = scale_errors(3)
    depth = perturbed(orbit, e)
    res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs,
                                frame_scale_options(formulation))
    assert res.reason == "ok" and res.optimized.all() and res.components == [[0, 1, 2, 3, 4, 5]]
    assert res.scales.dtype == np.float64 and res.scales.shape == (6,)
    assert np.max(np.abs(res.scales * (1 + e) - 1)) < 0.005
    assert res.n_matches == 15 * 150 and res.n_inliers == res.n_matches
    assert res.residual_after["median"] < 0.1 * res.residual_before["median"]
    assert res.iterations >= 1


def test_recovers_scales_on_a_sideways_translation(line: SyntheticSubmap) -> None:
    e = scale_errors(4)
    depth = perturbed(line, e)
    res = optimize_frame_scales(depth, depth > 0, line.K, line.T_world_cam, line.pairs)
    assert np.max(np.abs(res.scales * (1 + e) - 1)) < 0.005


def test_recovers_scales_with_20_percent_outliers(orbit_outliers: SyntheticSubmap) -> None:
    e = scale_errors(5)
    depth = perturbed(orbit_outliers, e)
    res = optimize_frame_scales(depth, depth > 0, orbit_outliers.K, orbit_outliers.T_world_cam,
                                orbit_outliers.pairs)
    assert res.reason == "ok"
    assert np.max(np.abs(res.scales * (1 + e) - 1)) < 0.01
    assert 0.7 < res.n_inliers / res.n_matches < 0.85  # 20 % random pixels are (nearly all) outliers


def test_paper_residual_collapses_where_the_relative_one_does_not(orbit_outliers: SyntheticSubmap) -> None:
    """The measured pitfall: the world-frame 3-D residual rewards shrinking scales (its residuals shrink
    with s); the default relative residual does not."""
    e = scale_errors(5)
    depth = perturbed(orbit_outliers, e)
    args = (depth, depth > 0, orbit_outliers.K, orbit_outliers.T_world_cam, orbit_outliers.pairs)
    paper = optimize_frame_scales(*args, frame_scale_options("world3d"))
    ours = optimize_frame_scales(*args, FrameScaleOptions())
    assert np.median(paper.scales * (1 + e)) < 0.7
    assert np.max(np.abs(ours.scales * (1 + e) - 1)) < 0.01


def test_zero_weights_remove_matches(orbit_outliers: SyntheticSubmap, orbit: SyntheticSubmap) -> None:
    """Prior weights: outliers with weight 0 give the same solution as the clean matches alone."""
    e = scale_errors(6)
    clean = perturbed(orbit, e)
    pairs = []
    for pc in orbit.pairs:
        bad = np.roll(pc.uv_j, 7, axis=0)  # wrong partners
        weight = np.concatenate([np.ones(len(pc.uv_i)), np.zeros(len(pc.uv_i))])
        pairs.append(PairMatches(pc.i, pc.j, np.concatenate([pc.uv_i, pc.uv_i]),
                                 np.concatenate([pc.uv_j, bad]), weight))
    a = optimize_frame_scales(clean, clean > 0, orbit.K, orbit.T_world_cam, orbit.pairs)
    b = optimize_frame_scales(clean, clean > 0, orbit.K, orbit.T_world_cam, pairs)
    np.testing.assert_allclose(a.scales, b.scales, rtol=1e-6)


def test_anchor_pins_its_frame(orbit: SyntheticSubmap) -> None:
    e = scale_errors(7)
    depth = perturbed(orbit, e)
    res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs,
                                FrameScaleOptions(anchor=2, anchor_sigma=1e-6))
    assert res.scales[2] == pytest.approx(1.0, abs=1e-5)
    # the others stay consistent with the anchor frame's (wrong) scale
    np.testing.assert_allclose(res.scales * (1 + e) / (1 + e[2]), 1.0, atol=0.005)


def test_mean_anchor_pins_the_mean_log_scale(orbit: SyntheticSubmap) -> None:
    """With a tight mean anchor the relative scales still come from the matches, and the absolute scale from
    all frames together: s_i = gmean(1 + e) / (1 + e_i)."""
    e = scale_errors(9)
    depth = perturbed(orbit, e)
    res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs,
                                FrameScaleOptions(anchor="mean", anchor_sigma=1e-6))
    assert np.mean(np.log(res.scales)) == pytest.approx(0.0, abs=1e-5)
    gmean = np.exp(np.mean(np.log1p(e)))
    np.testing.assert_allclose(res.scales * (1 + e) / gmean, 1.0, atol=0.005)
    # one frame or the mean, not both (one choice in the options; the benchmarks' old keywords still check it)
    with pytest.raises(InvalidInputError, match="not both"):
        frame_scale_options(anchor=1, mean_anchor=True)
    with pytest.raises(InvalidInputError, match="anchor"):
        FrameScaleOptions(anchor="both")  # type: ignore[arg-type]


def test_mean_anchor_beats_a_one_frame_anchor_when_the_baselines_cannot_fix_the_scale() -> None:
    """2 cm baselines and matches with 0.5 px noise: the absolute scale comes from the anchor. Zero-mean
    per-frame errors (5 %) average out over the frames; one anchored frame carries its own error into all."""
    sm = synthetic_submap(6, W, H, trajectory="line", baseline=0.02, matches_per_pair=150, seed=1)
    rng = np.random.default_rng(0)
    noisy = [PairMatches(p.i, p.j, p.uv_i, p.uv_j + rng.normal(0.0, 0.5, p.uv_j.shape)) for p in sm.pairs]
    err_one, err_mean = [], []
    for seed in range(8):
        e = np.random.default_rng(100 + seed).normal(0.0, 0.05, 6)
        depth = perturbed(sm, e)
        one = optimize_frame_scales(depth, depth > 0, sm.K, sm.T_world_cam, noisy, FrameScaleOptions(anchor=3))
        mean = optimize_frame_scales(depth, depth > 0, sm.K, sm.T_world_cam, noisy, FrameScaleOptions(anchor="mean"))
        err_one.append(np.abs(np.log(one.scales * (1 + e))).mean())  # remaining scale error per frame
        err_mean.append(np.abs(np.log(mean.scales * (1 + e))).mean())
    assert np.mean(err_mean) < 0.6 * np.mean(err_one)


def test_rigid_change_of_world_frame_does_not_change_scales(orbit: SyntheticSubmap) -> None:
    e = scale_errors(8)
    depth = perturbed(orbit, e)
    G = make_pose(quat_to_rotmat(np.array([0.3, -0.2, 0.5, 0.8])), np.array([4.0, -1.0, 2.5]))
    a = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs)
    b = optimize_frame_scales(depth, depth > 0, orbit.K, G @ orbit.T_world_cam, orbit.pairs)
    np.testing.assert_allclose(a.scales, b.scales, rtol=1e-6)


def test_two_frames_keep_unit_scale(orbit: SyntheticSubmap) -> None:
    e = scale_errors(9, 2)
    depth = perturbed(orbit, np.concatenate([e, np.zeros(4)]))[:2]
    pair = next(p for p in orbit.pairs if (p.i, p.j) == (1, 0))
    res = optimize_frame_scales(depth, depth > 0, orbit.K[:2], orbit.T_world_cam[:2], [pair])
    np.testing.assert_array_equal(res.scales, [1.0, 1.0])
    assert not res.optimized.any() and "min_frames" in res.reason and res.iterations == 0


def test_no_matches_keep_unit_scale(orbit: SyntheticSubmap) -> None:
    depth = perturbed(orbit, scale_errors(10))
    for pairs in ([], [PairMatches(1, 0, np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32))]):
        res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, pairs)
        np.testing.assert_array_equal(res.scales, np.ones(6))
        assert not res.optimized.any() and "no pair" in res.reason
        assert res.components == [[k] for k in range(6)]


def test_too_few_matches_per_pair_are_not_edges(orbit: SyntheticSubmap) -> None:
    depth = perturbed(orbit, scale_errors(11))
    few = [PairMatches(p.i, p.j, p.uv_i[:5], p.uv_j[:5]) for p in orbit.pairs]
    res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, few, FrameScaleOptions(min_matches=20))
    np.testing.assert_array_equal(res.scales, np.ones(6))
    assert "no pair" in res.reason


def test_disconnected_small_component_keeps_unit_scale(orbit: SyntheticSubmap) -> None:
    e = scale_errors(12)
    depth = perturbed(orbit, e)
    pairs = [p for p in orbit.pairs if max(p.i, p.j) <= 3 or (p.i, p.j) == (5, 4)]
    res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, pairs)
    assert res.components == [[0, 1, 2, 3], [4, 5]]
    np.testing.assert_array_equal(res.optimized, [True, True, True, True, False, False])
    np.testing.assert_array_equal(res.scales[4:], [1.0, 1.0])
    assert "[4, 5]" in res.reason
    assert np.max(np.abs(res.scales[:4] * (1 + e[:4]) - 1)) < 0.005


def test_two_components_are_solved_separately(orbit: SyntheticSubmap) -> None:
    e = scale_errors(13)
    depth = perturbed(orbit, e)
    pairs = [p for p in orbit.pairs if max(p.i, p.j) <= 2 or min(p.i, p.j) >= 3]
    res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, pairs)
    assert res.components == [[0, 1, 2], [3, 4, 5]] and res.reason == "ok"
    assert np.max(np.abs(res.scales * (1 + e) - 1)) < 0.005


def test_matches_on_invalid_depth_are_dropped(orbit: SyntheticSubmap) -> None:
    e = scale_errors(14)
    depth = perturbed(orbit, e)
    valid = depth > 0
    valid[:, :, : W // 2] = False  # left halves filtered out (e.g. low confidence)
    res = optimize_frame_scales(depth, valid, orbit.K, orbit.T_world_cam, orbit.pairs,
                                FrameScaleOptions(min_matches=10))
    assert 0 < res.n_matches < 15 * 150
    assert np.max(np.abs(res.scales[res.optimized] * (1 + e[res.optimized]) - 1)) < 0.005


def _world_gap(sm: SyntheticSubmap, p: PairMatches) -> np.ndarray:
    """World distance (m) between the two ends of each match, depth at the nearest pixel."""
    ends = []
    for f, uv in ((p.i, p.uv_i), (p.j, p.uv_j)):
        ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        z = sm.depth[f, vi, ui].astype(np.float64)
        K = sm.K[f]
        X = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
        ends.append(X @ sm.T_world_cam[f, :3, :3].T + sm.T_world_cam[f, :3, 3])
    return np.linalg.norm(ends[0] - ends[1], axis=1)


def test_exact_matches_helper(orbit: SyntheticSubmap) -> None:
    rng = np.random.default_rng(0)
    good = exact_matches(orbit.depth, orbit.K, orbit.T_world_cam, 3, 1, 80, rng)
    assert good.uv_i.shape == good.uv_j.shape == (80, 2) and good.uv_i.dtype == np.float32
    assert np.max(_world_gap(orbit, good)) < 0.05  # half a pixel of depth slope at most
    mixed = exact_matches(orbit.depth, orbit.K, orbit.T_world_cam, 3, 1, 80, rng, outlier_fraction=0.5)
    assert 30 <= np.sum(_world_gap(orbit, mixed) > 0.1) <= 40


def test_rejects_bad_input(orbit: SyntheticSubmap) -> None:
    d, K, T = orbit.depth, orbit.K, orbit.T_world_cam
    v = d > 0
    pairs = orbit.pairs
    p0 = pairs[0]
    cases = [
        dict(depth=d[0]),
        dict(valid=v[:, :-1]),
        dict(K=K[:5]),
        dict(T_world_cam=T[:5]),
        dict(pairs=[PairMatches(0, 6, p0.uv_i, p0.uv_j)]),
        dict(pairs=[PairMatches(2, 2, p0.uv_i, p0.uv_j)]),
        dict(pairs=[PairMatches(1, 0, p0.uv_i, p0.uv_j[:-1])]),
        dict(pairs=[PairMatches(1, 0, p0.uv_i[:, :1], p0.uv_j[:, :1])]),
        dict(pairs=[PairMatches(1, 0, p0.uv_i, p0.uv_j, np.ones(3))]),
        dict(pairs=[PairMatches(1, 0, p0.uv_i, p0.uv_j, -np.ones(len(p0.uv_i)))]),
        dict(huber_k=0.0),
        dict(prior_sigma=-1.0),
        dict(anchor=6),
        dict(formulation="nope"),
        dict(max_iterations=0),
    ]
    for case in cases:
        args = dict(depth=d, valid=v, K=K, T_world_cam=T, pairs=pairs)
        kw = {k: case.pop(k) for k in list(case) if k not in args}
        args.update(case)
        with pytest.raises(InvalidInputError):  # bad options are refused when they are made, or by the solver
            optimize_frame_scales(args["depth"], args["valid"], args["K"], args["T_world_cam"], args["pairs"],
                                  frame_scale_options(**kw))
    bad = T.copy()
    bad[0, :3, :3] *= 2.0
    with pytest.raises(GeometryError):
        optimize_frame_scales(d, v, K, bad, pairs)


def test_without_baseline_support_the_prior_keeps_the_absolute_scale() -> None:
    """2 mm between frames, far below translation_sigma: the baselines cannot fix the absolute scale, so
    the weak prior keeps the geometric mean of the scales at 1 while the matches still fix every
    frame's scale relative to the others."""
    sm = synthetic_submap(6, W, H, trajectory="line", baseline=0.002, matches_per_pair=150, seed=2)
    e = scale_errors(25)  # common factor: the true scales have a geometric mean of 1.074
    depth = perturbed(sm, e)
    res = optimize_frame_scales(depth, depth > 0, sm.K, sm.T_world_cam, sm.pairs,
                                FrameScaleOptions(translation_sigma=0.02))
    assert res.reason == "ok"
    assert np.exp(np.mean(np.log(res.scales))) == pytest.approx(1.0, abs=0.02)  # None: 1.05
    corrected = res.scales * (1 + e)
    np.testing.assert_allclose(corrected / np.exp(np.mean(np.log(corrected))), 1.0, atol=0.005)


def test_translation_offsets_leave_well_supported_scales_alone(orbit: SyntheticSubmap) -> None:
    e = scale_errors(16)
    depth = perturbed(orbit, e)
    for ts in (None, 0.005, 0.02):
        res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs,
                                    FrameScaleOptions(translation_sigma=ts))
        assert np.max(np.abs(res.scales * (1 + e) - 1)) < 0.005, ts


def _tilt_field(sm: SyntheticSubmap, seed: int, size: float = 0.03) -> np.ndarray:
    """A per-frame planar tilt exp(a x + b y) ``(N, H, W)`` (a, b ~ N(0, size^2), x, y in [-1, 1])."""
    ab = np.random.default_rng(seed).normal(0.0, size, (len(sm.depth), 2))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = (u - (W - 1) / 2) / (W / 2), (v - (H - 1) / 2) / (H / 2)
    return np.exp(ab[:, 0, None, None] * x + ab[:, 1, None, None] * y)


def test_short_parallax_holds_the_common_scale_at_the_depths_mean() -> None:
    """1 cm steps at 2-4 m (parallax < 2 %): with a tilt in every frame, the translation priors pull the common
    scale down (attenuation); with ``pin_parallax`` the mean log-scale stays the depth's own and the relative
    scales still come from the matches."""
    sm = synthetic_submap(6, W, H, trajectory="line", baseline=0.01, matches_per_pair=150, seed=1)
    free_bias, held_bias = [], []
    for seed in range(4):
        e = np.random.default_rng(200 + seed).normal(0.0, 0.03, 6)
        depth = (sm.depth * (1 + e)[:, None, None] * _tilt_field(sm, seed)).astype(np.float32)
        args = (depth, depth > 0, sm.K, sm.T_world_cam, sm.pairs)
        free = optimize_frame_scales(*args, FrameScaleOptions(anchor="mean"))
        held = optimize_frame_scales(*args, FrameScaleOptions(anchor="mean", pin_parallax=0.05))
        assert held.diagnostics["common_pinned"] and held.diagnostics["parallax"][0] < 0.05
        assert not free.diagnostics["common_pinned"]
        assert np.mean(np.log(held.scales)) == pytest.approx(0.0, abs=2e-3)
        free_bias.append(np.mean(np.log(free.scales)))
        held_bias.append(np.mean(np.log(held.scales)))
        # relative scales: as good as without the hold
        rel = np.log(held.scales * (1 + e))
        assert np.max(np.abs(rel - rel.mean())) < 0.02
    assert np.mean(free_bias) < -0.003  # the attenuation the hold removes
    assert abs(np.mean(held_bias)) < 0.002


def test_wide_parallax_keeps_the_baselines_scale(orbit: SyntheticSubmap) -> None:
    """An orbit's baselines fix the absolute scale: ``pin_parallax`` does not hold it, the solution is the same."""
    e = scale_errors(31)
    depth = perturbed(orbit, e)
    args = (depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs)
    a = optimize_frame_scales(*args, FrameScaleOptions(anchor="mean"))
    b = optimize_frame_scales(*args, FrameScaleOptions(anchor="mean", pin_parallax=0.05, max_common=0.1))
    assert b.diagnostics["parallax"][0] > 0.05 and not b.diagnostics["common_pinned"]
    np.testing.assert_allclose(a.scales, b.scales, rtol=1e-9)


def test_a_common_move_beyond_max_common_is_held(orbit: SyntheticSubmap) -> None:
    """A depth source 6 % too far in every frame: the baselines say so, but a move of the submap's common scale
    beyond ``max_common`` is taken for the matched pixels' own error and held (the premise of the mean anchor:
    the source is metric on average); relative scales are still solved."""
    e = np.full(6, 0.06) + scale_errors(32) * 0.1
    depth = perturbed(orbit, e)
    args = (depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs)
    free = optimize_frame_scales(*args, FrameScaleOptions(anchor="mean"))
    held = optimize_frame_scales(*args, FrameScaleOptions(anchor="mean", max_common=0.03))
    assert np.mean(np.log(free.scales)) < -0.03  # the baselines found the common error
    assert np.mean(np.log(held.scales)) == pytest.approx(0.0, abs=2e-3)
    assert "common move" in held.diagnostics["common_pinned"][0]["why"]
    rel = np.log(held.scales * (1 + e))
    assert np.max(np.abs(rel - rel.mean())) < 0.005


def test_map_config_sets_how_far_the_baselines_move_the_common_scale(orbit: SyntheticSubmap) -> None:
    """A submap whose depth is 8 % long in every frame (exact matches, true poses): with the map defaults
    (``frame_scale_anchor_sigma`` 0.05, ``frame_scale_translation_sigma`` 2 cm) the depth's own scale is trusted
    and most of the common error stays; with a looser anchor and a tighter translation prior the baselines fix
    more of it. ``FrameScaleOptions.for_map`` carries both fields."""
    from scarf_service.engine.config import MapConfig

    depth = (orbit.depth * 1.08).astype(np.float32)

    def common_error(config: MapConfig) -> float:
        opts = FrameScaleOptions.for_map(config, 6)
        assert opts.anchor_sigma == config.frame_scale_anchor_sigma
        assert opts.translation_sigma == config.frame_scale_translation_sigma
        res = optimize_frame_scales(depth, depth > 0, orbit.K, orbit.T_world_cam, orbit.pairs, opts)
        return abs(float(np.mean(np.log(res.scales * 1.08))))

    trusted = common_error(MapConfig())
    looser = common_error(MapConfig(frame_scale_anchor_sigma=0.3, frame_scale_translation_sigma=0.002))
    assert looser < 0.5 * trusted, (trusted, looser)
