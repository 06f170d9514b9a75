"""Per-frame low-order depth correction (engine.depth_correction): a known tilt is found and removed, depth
without such an error is left alone, errors of another form are gated out, and the pipeline records and undoes
it."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine import depth_correction as dc
from scarf_service.engine.config import MapConfig
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.depth_correction import (
    COMMON_MIN_GAIN,
    DepthCorrection,
    fit_common_mode,
    fit_depth_correction,
    pair_folds,
    sparse_ends,
)
from scarf_service.engine.frame_scale import PairMatches
from scarf_service.engine.pipeline import build_submap, stored_prediction, submap_summary
from scarf_service.engine.types import Frame

W, H = 200, 150
K1 = np.array([[160.0, 0, (W - 1) / 2], [0, 160.0, (H - 1) / 2], [0, 0, 1]])
TILT = np.array([[0.0, 0.0], [0.02, -0.01], [-0.015, 0.02], [0.025, 0.015], [-0.02, -0.025], [0.01, 0.0]])


@pytest.fixture(scope="module")
def views() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(images (6, H, W, 3) uint8, exact z-depth (6, H, W) m, K (6, 3, 3), T_world_cam (6, 4, 4)) of the analytic
    room seen from a 30-degree orbit."""
    scene = default_room(seed=4)
    T = np.stack(orbit_trajectory(6, radius=1.0, arc_deg=30.0))
    rendered = [scene.render(K1, W, H, t) for t in T]
    return (np.stack([r[0] for r in rendered]), np.stack([r[1] for r in rendered]).astype(np.float32),
            np.repeat(K1[None], 6, axis=0), T)


def _xy() -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return (u - (W - 1) / 2) / (W / 2), (v - (H - 1) / 2) / (H / 2)


def _noisy(depth: np.ndarray, field: np.ndarray, seed: int = 0, noise: float = 0.004) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = depth * field * (1.0 + noise * rng.normal(size=depth.shape))
    return np.where(depth > 0, d, 0.0).astype(np.float32)


def _tilted(depth: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    x, y = _xy()
    return 1.0 + tilt[:, 0, None, None] * x + tilt[:, 1, None, None] * y


def _log_error(d: np.ndarray, D: np.ndarray) -> np.ndarray:
    ok = (d > 0) & (D > 0)
    return np.array([np.mean(np.abs(np.log(d[i][ok[i]] / D[i][ok[i]]))) for i in range(len(d))])


def test_a_known_tilt_is_found_and_removed(views: tuple) -> None:
    _, D, K, T = views
    d = _noisy(D, _tilted(D, TILT))
    c = fit_depth_correction(d, d > 0, K, T, "tilt")
    assert c.reason == "ok" and c.applied
    corrected = c.apply(d)
    # the fitted field undoes the tilt: coefficients about -TILT (log units), mean error down to the noise
    acc = c.accepted
    assert acc.sum() >= 5
    assert np.max(np.abs(c.coeffs[acc] + TILT[acc])) < 0.006
    before, after = _log_error(d, D), _log_error(corrected, D)
    assert after.mean() < 0.5 * before.mean()
    assert c.residual_after < 0.5 * c.residual_before
    # the gauge: the submap's mean log-scale is not moved
    assert abs(float(np.mean(c.log_scale[acc]))) < 1e-3


def test_depth_without_such_an_error_is_left_alone(views: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    _, D, K, T = views
    exact = fit_depth_correction(D, D > 0, K, T, "tilt")
    assert not exact.applied and not exact.accepted.any()
    np.testing.assert_array_equal(exact.apply(D), np.where(D > 0, D, 0.0))
    noisy = _noisy(D, np.ones_like(D), seed=3, noise=0.008)
    c = fit_depth_correction(noisy, noisy > 0, K, T, "quadratic")
    assert not c.applied, c.reason
    # the adequacy pre-check stops it: with every frame free the field explains little of the held-out residual
    assert c.per_frame_gain is None and c.diagnostics["precheck"]["quick_ratio"] > dc.MAX_ADEQUATE_RATIO
    # without the pre-check the cross-validation rejects every frame: nothing carries over to held-out pairs
    monkeypatch.setattr(dc, "ADEQUACY_PRECHECK", False)
    c = fit_depth_correction(noisy, noisy > 0, K, T, "quadratic")
    assert not c.applied, c.reason
    assert np.all(np.abs(c.per_frame_gain) < 0.05)


def test_adequacy_precheck_changes_no_decision(views: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """The pre-check (and its quick first step) only stops fits that the later gates would reject: accepted and
    rejected corrections, coefficients included, are the same with it and without it."""
    _, D, K, T = views
    cases = [_noisy(D, np.ones_like(D), seed=3, noise=0.008), _noisy(D, _tilted(D, TILT), seed=4)]
    accepted = 0
    for d in cases:
        for mode in ("tilt", "quadratic", "grid"):
            with_pre = fit_depth_correction(d, d > 0, K, T, mode)
            monkeypatch.setattr(dc, "ADEQUACY_PRECHECK", False)
            without = fit_depth_correction(d, d > 0, K, T, mode)
            monkeypatch.setattr(dc, "ADEQUACY_PRECHECK", True)
            assert np.array_equal(with_pre.accepted, without.accepted), (mode, with_pre.reason, without.reason)
            np.testing.assert_array_equal(with_pre.coeffs, without.coeffs)
            np.testing.assert_array_equal(with_pre.log_scale, without.log_scale)
            accepted += int(with_pre.applied)
    assert accepted >= 1  # the tilted views are corrected: the path where the pre-check's fit is reused


def test_an_error_of_another_form_is_gated_out(views: tuple) -> None:
    """A per-frame high-order warp (3 cycles per image) is not a tilt: a tilt fitted to it explains little of
    the transfer residual, and the stage keeps nothing."""
    _, D, K, T = views
    x, y = _xy()
    rng = np.random.default_rng(5)
    ph = rng.uniform(0, 2 * np.pi, (6, 2))
    warp = 1.0 + 0.02 * np.sin(3 * np.pi * x[None] + ph[:, :1, None]) * np.cos(3 * np.pi * y[None] + ph[:, 1:, None])
    d = _noisy(D, warp, seed=1, noise=0.002)
    c = fit_depth_correction(d, d > 0, K, T, "tilt")
    assert not c.applied
    assert "explains too little" in c.reason or "carries over" in c.reason


def test_a_frame_without_overlap_is_not_corrected(views: tuple) -> None:
    _, D, K, T = views
    d = _noisy(D, _tilted(D, TILT))
    valid = d > 0
    valid[5] = False  # frame 5 has no usable depth: nothing to fit, nothing to change
    c = fit_depth_correction(d, valid, K, T, "tilt", pairs=[(i, j) for i in range(5) for j in range(5) if i != j])
    assert not c.accepted[5] and np.all(c.coeffs[5] == 0)


def test_pair_folds_give_every_frame_partners_in_both() -> None:
    pairs = [(i, j) for i in range(6) for j in range(6) if i != j]
    A, B = pair_folds(pairs, 6)
    assert sorted(A + B) == sorted(pairs) and not set(A) & set(B)
    for f in range(6):
        assert any(f in p for p in A) and any(f in p for p in B)


def test_apply_and_undo_are_inverse(views: tuple) -> None:
    _, D, _, _ = views
    c = DepthCorrection(mode="tilt_shift", log_scale=np.full(6, 0.01), coeffs=TILT.copy(), shift=np.full(6, 0.01),
                        median_depth=np.full(6, 2.0), accepted=np.ones(6, bool), reason="ok")
    d = c.apply(D, with_scale=False)
    np.testing.assert_allclose(c.undo(d.astype(np.float64)), np.where(D > 0, D, 0), rtol=1e-5, atol=1e-5)
    again = DepthCorrection.from_summary(c.summary())
    np.testing.assert_allclose(again.apply(D), c.apply(D))
    # with an inverse-depth shift (the common stage's range term), applied last
    c.inv_shift = np.full(6, -0.03)
    d = c.apply(D, with_scale=False)
    ok = D > 0
    base = _no_shift(c).apply(D, with_scale=False)
    np.testing.assert_allclose(1.0 / d[ok], 1.0 / base[ok] - 0.03, rtol=1e-5)
    np.testing.assert_allclose(c.undo(d.astype(np.float64)), np.where(ok, D, 0), rtol=1e-5, atol=1e-5)
    again = DepthCorrection.from_summary(c.summary())
    np.testing.assert_allclose(again.apply(D), c.apply(D))


def _no_shift(c: DepthCorrection) -> DepthCorrection:
    return DepthCorrection(mode=c.mode, log_scale=c.log_scale, coeffs=c.coeffs, shift=c.shift,
                           median_depth=c.median_depth, accepted=c.accepted, reason=c.reason)


def test_the_pipeline_records_applies_and_undoes_it(views: tuple) -> None:
    images, D, _, T = views
    d = _noisy(D, _tilted(D, TILT), seed=2)
    frames = [Frame(f"k{i}", 0.5 * i, images[i], K1, T[i], d[i], np.ones_like(d[i])) for i in range(6)]
    cfg = MapConfig(batch_size=6, processing_resolution=196, keyframe_selection="all", depth_source="uploaded",
                    depth_correction="tilt")
    sm = build_submap("s", frames, cfg, UploadedDepth(), None)
    s = submap_summary(sm)["depth_correction"]
    assert s["mode"] == "tilt" and s["applied"] and len(s["accepted"]) == 6 and sum(s["accepted"]) >= 5
    assert np.asarray(s["coeffs"]).shape == (6, 2)
    off = build_submap("s", frames, cfg.model_copy(update={"depth_correction": "off"}), UploadedDepth(), None)
    assert submap_summary(off)["depth_correction"] is None
    # the corrected submap is closer to the exact depth than the uncorrected one
    from scarf_service.engine.resize import resize_depth
    gt = np.stack([resize_depth(x, sm.depth.shape[1:][::-1]) for x in D])
    assert _log_error(sm.depth, gt).mean() < 0.7 * _log_error(off.depth, gt).mean()
    # a rebuild starts from the depth as it came in: frame scales and the field undone
    pred = stored_prediction(sm)
    ok = (pred.depth > 0) & (off.depth > 0)
    base = off.depth / off.frame_scales[:, None, None]
    assert np.median(np.abs(np.log(pred.depth[ok] / base[ok]))) < 2e-3


# --- the common field from the sparse matches (mode tilt_metric) ---------------------------------------------------

COMMON = np.array([0.012, -0.01])  # a tilt shared by all six frames (log units at the border)


@pytest.fixture(scope="module")
def wide_views() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Like ``views`` on a 60-degree orbit (baselines of 0.25 m between neighbours: the matches triangulate)."""
    scene = default_room(seed=4)
    T = np.stack(orbit_trajectory(6, radius=1.2, arc_deg=60.0))
    rendered = [scene.render(K1, W, H, t) for t in T]
    return (np.stack([r[0] for r in rendered]), np.stack([r[1] for r in rendered]).astype(np.float32),
            np.repeat(K1[None], 6, axis=0), T)


def _exact_matches(D: np.ndarray, K: np.ndarray, T: np.ndarray, seed: int = 0, px: float = 0.3,
                   step: int = 9) -> list[PairMatches]:
    """Feature-like matches between every pair of frames: frame i's pixels on a grid, moved into j
    with the EXACT depth and the poses, both ends perturbed by ``px`` pixels of noise."""
    rng = np.random.default_rng(seed)
    n, h, w = D.shape
    v, u = np.mgrid[step // 2:h:step, step // 2:w:step]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            z = D[i][v, u].ravel()
            ok = z > 0
            uv = np.stack([u.ravel(), v.ravel()], 1)[ok].astype(np.float64)
            X = np.stack([(uv[:, 0] - K[i, 0, 2]) / K[i, 0, 0], (uv[:, 1] - K[i, 1, 2]) / K[i, 1, 1],
                          np.ones(len(uv))]) * z[ok]
            Tji = np.linalg.inv(T[j]) @ T[i]
            P = Tji[:3, :3] @ X + Tji[:3, 3:4]
            uvj = np.stack([K[j, 0, 0] * P[0] / P[2] + K[j, 0, 2], K[j, 1, 1] * P[1] / P[2] + K[j, 1, 2]], 1)
            inb = (P[2] > 0) & (uvj[:, 0] > 1) & (uvj[:, 0] < w - 2) & (uvj[:, 1] > 1) & (uvj[:, 1] < h - 2)
            # keep only matches whose end in j sees the same surface (no occlusion)
            zj = D[j][np.rint(uvj[inb, 1]).astype(int), np.rint(uvj[inb, 0]).astype(int)]
            vis = np.abs(zj / P[2][inb] - 1) < 0.02
            a, b = uv[inb][vis], uvj[inb][vis]
            out.append(PairMatches(i=i, j=j, uv_i=(a + px * rng.normal(size=a.shape)).astype(np.float32),
                                   uv_j=(b + px * rng.normal(size=b.shape)).astype(np.float32)))
    return out


def _tilt_error(d: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Per frame (N, 3): least-squares (c, a, b) of log(d / D) ~ c + a x + b y."""
    x, y = _xy()
    out = []
    for i in range(len(d)):
        ok = (d[i] > 0) & (D[i] > 0)
        A = np.stack([np.ones(ok.sum()), x[ok], y[ok]], 1)
        out.append(np.linalg.lstsq(A, np.log(d[i][ok] / D[i][ok]), rcond=None)[0])
    return np.array(out)


def test_sparse_ends_triangulate_exact_depth(wide_views: tuple) -> None:
    """With exact depth the triangulated depth agrees with it (r about 0), and the uncertainty grows as the
    baseline shrinks."""
    _, D, K, T = wide_views
    ends = sparse_ends(D, D > 0, K, T, _exact_matches(D, K, T))
    assert len(ends) > 1000
    assert abs(float(np.median(ends.r))) < 2e-3
    assert float(np.median(np.abs(ends.r))) < 3 * float(np.median(ends.sigma))
    near = np.array([ends.pairs[p][1] - ends.pairs[p][0] == 1 for p in ends.pair])
    assert np.median(ends.sigma[near]) > 1.5 * np.median(ends.sigma[~near])


def test_a_common_tilt_and_scale_are_corrected_from_the_matches(wide_views: tuple) -> None:
    """Per-frame tilts plus a tilt and a scale error common to all frames: the relative mode removes the per-frame
    part only (its gauge keeps the common part); tilt_metric also removes the common part, from the matches
    triangulated with the poses."""
    _, D, K, T = wide_views
    d = _noisy(D, _tilted(D, TILT + COMMON) * 1.015)
    matches = _exact_matches(D, K, T)
    rel = fit_depth_correction(d, d > 0, K, T, "tilt", matches=matches)
    met = fit_depth_correction(d, d > 0, K, T, "tilt_metric", matches=matches)
    assert rel.applied and met.applied and met.diagnostics["common"]["reason"] == "ok", met.diagnostics["common"]
    e_rel, e_met = _tilt_error(rel.apply(d), D), _tilt_error(met.apply(d), D)
    # the common part (mean over the frames) left by the relative mode, removed by the metric one
    assert np.abs(e_rel.mean(0)[1:] - COMMON).max() < 0.004 and abs(e_rel.mean(0)[0]) > 0.01
    assert np.abs(e_met.mean(0)).max() < 0.003
    assert np.abs(e_met).max() < 0.006  # every frame: scale and tilt within 0.6 %
    assert np.abs(e_met).mean() < 0.5 * np.abs(e_rel).mean()


def test_exact_depth_is_left_alone_by_the_metric_mode(wide_views: tuple) -> None:
    _, D, K, T = wide_views
    matches = _exact_matches(D, K, T)
    c = fit_depth_correction(D, D > 0, K, T, "tilt_metric", matches=matches)
    assert not c.applied and not np.any(c.coeffs) and not np.any(c.log_scale)
    # the common stage on its own finds nothing worth correcting either
    theta, info = fit_common_mode(sparse_ends(D, D > 0, K, T, matches))
    assert theta is None, info
    assert info["gain"] < COMMON_MIN_GAIN


def test_a_scale_error_shared_by_every_frame_is_corrected_from_the_baselines(wide_views: tuple) -> None:
    """Every frame's depth 8 % too deep and nothing else (a depth source's per-scene bias): the relative stage has
    nothing to fit, frame opt's mean anchor would keep the bias, and the common stage, scale only, removes it from
    the matches triangulated with the poses; the record says it was a scale-only fit."""
    _, D, K, T = wide_views
    d = _noisy(D, np.full(D.shape, 1.08), seed=5)
    c = fit_depth_correction(d, d > 0, K, T, "tilt_metric", matches=_exact_matches(D, K, T))
    common = c.diagnostics["common"]
    assert c.applied and common["reason"] == "ok" and common["scale_only"], common
    assert abs(float(np.mean(c.log_scale)) + np.log(1.08)) < 0.004
    assert not np.any(c.coeffs) and not np.any(c.inv_shift)  # a scale, no field, no range term
    ok = (D > 0) & (d > 0)
    assert float(np.median(np.abs(np.log(c.apply(d)[ok] / D[ok])))) < 0.008


def test_a_depth_dependent_bias_shared_by_every_frame_is_corrected_from_the_baselines(
        wide_views: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every frame's depth off by an affine error of the inverse depth, 1 / d = 1 / (1.03 D) - 0.025 / m (3 % at
    zero range, growing with it: a depth source's disparity offset; 8-12 % at this room's 2-3.5 m): one common scale
    leaves a range-dependent error, the common stage's inverse-depth shift removes it, and the record says which
    model was kept. The same error is worse corrected by the scale alone."""
    _, D, K, T = wide_views
    with np.errstate(divide="ignore"):
        biased = np.where(D > 0, 1.0 / (1.0 / (1.03 * D) - 0.025), 0.0)
    d = _noisy(biased, np.ones(D.shape), seed=11)
    matches = _exact_matches(D, K, T)
    c = fit_depth_correction(d, d > 0, K, T, "tilt_metric", matches=matches)
    common = c.diagnostics["common"]
    assert c.applied and common["reason"] == "ok" and common.get("model") == "scale_shift", common
    ok = (D > 0) & (c.apply(d) > 0)
    err = np.abs(np.log(c.apply(d)[ok] / D[ok]))
    assert float(np.median(err)) < 0.006 and float(np.percentile(err, 95)) < 0.02
    monkeypatch.setattr(dc, "COMMON_SHIFT", False)
    s = fit_depth_correction(d, d > 0, K, T, "tilt_metric", matches=matches)
    ok_s = (D > 0) & (s.apply(d) > 0)
    assert float(np.median(np.abs(np.log(s.apply(d)[ok_s] / D[ok_s])))) > 2 * float(np.median(err))


def test_a_shared_scale_is_not_corrected_where_the_baselines_are_short(wide_views: tuple) -> None:
    """The same 8 % bias seen by frames 2 mm apart: the triangulation cannot tell it, nothing is corrected."""
    _, D, K, T = wide_views
    T_short = T.copy()
    T_short[:, :3, 3] = T[0, :3, 3] + 0.002 * (T[:, :3, 3] - T[0, :3, 3]) / max(
        float(np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3])), 1e-9)
    d = D * np.float32(1.08)
    theta, info = fit_common_mode(sparse_ends(d, d > 0, K, T_short, _exact_matches(D, K, T_short)), scale_only=True)
    assert theta is None, info


def test_an_uncertain_shared_scale_is_applied_shrunk_by_its_uncertainty(
        wide_views: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """A 15 % shared bias seen over 0.3 m of baselines with 1 px match noise: C is significant but less certain than
    trusted (posterior std above ``COMMON_MAX_STD``, the estimate itself two of its stds too large here). It is applied
    shrunk toward 0 by 3 uncertainties: the same sign, smaller, and nearer the truth than no correction; without the
    shrinkage such a C is refused."""
    _, D, K, T = wide_views
    T_short = T.copy()
    T_short[:, :3, 3] = T[0, :3, 3] + 0.3 * (T[:, :3, 3] - T[0, :3, 3]) / max(
        float(np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3])), 1e-9)
    d = _noisy(D, np.full(D.shape, 1.15), seed=5)
    ends = sparse_ends(d, d > 0, K, T_short, _exact_matches(D, K, T_short, px=1.0))
    theta, info = fit_common_mode(ends, scale_only=True)
    assert theta is not None and info["std"][0] > dc.COMMON_MAX_STD, info
    truth = -np.log(1.15)
    assert info["shrunk_from"] < theta[0] < 0.0
    assert abs(theta[0] - truth) < 0.5 * abs(truth)  # most of the bias removed, none overshot
    monkeypatch.setattr(dc, "COMMON_SCALE_SHRINK", False)
    theta, info = fit_common_mode(ends, scale_only=True)
    assert theta is None and "posterior std" in info["reason"], info


def test_a_common_scale_undoing_frame_opts_move_is_applied(wide_views: tuple, monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    """Frame opt moved the frames' common scale by +5 % and the depth is now 6 % too deep: the source's own scale
    (C + moved, about -1 %) is within its uncertainty of 0, but C itself (-6 %) is many times its own: it is applied
    (``COMMON_SCALE_OWN_Z``, at the higher bar ``COMMON_SCALE_OWN_MIN_Z``); without that test it is refused."""
    _, D, K, T = wide_views
    d = _noisy(D, np.full(D.shape, 1.06), seed=5)
    ends = sparse_ends(d, d > 0, K, T, _exact_matches(D, K, T))
    theta, info = fit_common_mode(ends, scale_only=True, moved=0.05)
    assert theta is not None and abs(theta[0] + np.log(1.06)) < 0.005, info
    monkeypatch.setattr(dc, "COMMON_SCALE_OWN_Z", False)
    theta, info = fit_common_mode(ends, scale_only=True, moved=0.05)
    assert theta is None and "the source's scale" in info["reason"], info


def test_a_shared_scale_is_corrected_where_the_common_tilt_is_refused(wide_views: tuple) -> None:
    """Per-frame tilts (the relative stage corrects them) and a 12 % shared scale, seen over 0.5 m of baselines with
    1 px match noise: the common tilt is too uncertain to apply, and the common scale alone is fitted instead
    (``COMMON_SCALE_WHERE_TILT_REFUSED``); the record keeps the tilt's verdict."""
    _, D, K, T = wide_views
    T_short = T.copy()
    T_short[:, :3, 3] = T[0, :3, 3] + 0.5 * (T[:, :3, 3] - T[0, :3, 3]) / max(
        float(np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3])), 1e-9)
    d = _noisy(D, _tilted(D, TILT) * 1.12, seed=6)
    c = fit_depth_correction(d, d > 0, K, T_short, "tilt_metric", matches=_exact_matches(D, K, T_short, px=1.0))
    common = c.diagnostics["common"]
    assert c.applied and common["reason"] == "ok" and common["scale_only"], common
    assert "posterior std" in common["tilt"]["reason"], common["tilt"]
    assert abs(float(np.mean(c.log_scale)) + np.log(1.12)) < 0.03  # most of the 11.3 % (log) removed


def test_a_common_scale_is_refused_where_it_is_small_or_not_common(wide_views: tuple) -> None:
    """Scale-only gates: a shared 1 % bias is within 3 x the 0.5 % systematic floor of a baseline-derived scale
    (the focal length's calibration), so it is left alone; frames whose own scales disagree (what frame opt's
    relative scales may leave under another error) give a common C whose leave-one-frame-out spread is large, or are
    better explained one scale per frame: no common one is applied."""
    _, D, K, T = wide_views
    matches = _exact_matches(D, K, T)
    small = _noisy(D, np.full(D.shape, 1.01), seed=7)
    theta, info = fit_common_mode(sparse_ends(small, small > 0, K, T, matches), scale_only=True, relaxed=True)
    assert theta is None and "systematic floor" in info["reason"], info
    per_frame = np.array([1.10, 1.0, 1.12, 1.02, 1.11, 1.0])[:, None, None]
    d = _noisy(D, np.broadcast_to(per_frame, D.shape), seed=8)
    theta, info = fit_common_mode(sparse_ends(d, d > 0, K, T, matches), scale_only=True, relaxed=True)
    # the leave-one-frame-out spread of C says how little one common scale means here (or, where it does not,
    # the per-frame model's held-out cost)
    assert theta is None and ("one scale per frame" in info["reason"] or info["jackknife_std"] > 0.01), info


def test_a_common_radial_warp_is_not_taken_for_a_common_tilt(wide_views: tuple) -> None:
    """The same radial warp in every frame (a lens-like bias): the matches see it, and a common quadratic field
    explains them better than a tilt, so the common stage abstains (and so does the relative one)."""
    _, D, K, T = wide_views
    x, y = _xy()
    d = _noisy(D, np.broadcast_to(1.0 + 0.04 * (x * x + y * y - 2.0 / 3.0), D.shape), seed=4)
    matches = _exact_matches(D, K, T)
    theta, info = fit_common_mode(sparse_ends(d, d > 0, K, T, matches))
    assert theta is None and "quadratic" in info["reason"], info
    c = fit_depth_correction(d, d > 0, K, T, "tilt_metric", matches=matches)
    assert not c.applied


def test_short_baselines_do_not_fix_the_common_field(wide_views: tuple) -> None:
    """Frames 2 mm apart (a camera rotating in place): the triangulated depths are too uncertain to say anything
    about the common scale and tilt, so nothing common is corrected however the depth is off."""
    _, D, K, T = wide_views
    T_short = T.copy()
    T_short[:, :3, 3] = T[0, :3, 3] + 0.002 * (T[:, :3, 3] - T[0, :3, 3]) / max(
        float(np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3])), 1e-9)
    d = D * np.float32(1.03)
    ends = sparse_ends(d, d > 0, K, T_short, _exact_matches(D, K, T_short))
    theta, info = fit_common_mode(ends)
    assert theta is None, info


@pytest.mark.slow  # SIFT and a whole submap build
def test_the_pipeline_records_the_common_field_and_undoes_it(wide_views: tuple) -> None:
    """Through build_submap with SIFT matches: the record says what the common stage did, and a rebuild starts
    from the depth as it came in (the frame scales, with the common log-scale folded in, and the field undone)."""
    from scarf_service.engine.matching.sift import SiftMatcher
    from scarf_service.engine.resize import resize_depth

    images, D, _, T = wide_views
    d = _noisy(D, _tilted(D, TILT + COMMON) * 1.015, seed=6)
    frames = [Frame(f"k{i}", 0.5 * i, images[i], K1, T[i], d[i], np.ones_like(d[i])) for i in range(6)]
    # denoise off: its 0.4 % pixel noise would be smoothed away (engine.denoise), and the stored depth is then not the
    # raw depth this test compares the undone one with
    cfg = MapConfig(batch_size=6, processing_resolution=196, keyframe_selection="all", depth_source="uploaded",
                    depth_correction="tilt_metric", denoise=False)
    sm = build_submap("s", frames, cfg, UploadedDepth(), SiftMatcher())
    s = submap_summary(sm)["depth_correction"]
    assert s["mode"] == "tilt_metric" and s["applied"]
    common = s["common"]
    assert isinstance(common["reason"], str) and common["ends"] > 0 and len(common["relative_accepted"]) == 6
    pred = stored_prediction(sm)
    size = sm.depth.shape[1:][::-1]
    raw = np.stack([resize_depth(x, size) for x in d])
    ok = (pred.depth > 0) & (raw > 0)
    assert np.median(np.abs(np.log(pred.depth[ok] / raw[ok]))) < 2e-3


@pytest.mark.slow  # SIFT and two submap builds
def test_the_pipeline_corrects_a_shared_scale_where_the_baselines_allow(wide_views: tuple) -> None:
    """Through build_submap with SIFT matches: every frame 7 % too deep. With the orbit's 0.25 m baselines frame
    opt cannot move the mean off its anchor but the common stage (scale only) does, and the record says so; the
    same frames with the camera rotating in place (2 mm baselines: frame opt pins the common scale) keep it."""
    from scarf_service.engine.matching.sift import SiftMatcher

    images, D, _, T = wide_views
    d = _noisy(D, np.full(D.shape, 1.07), seed=9)
    cfg = MapConfig(batch_size=6, processing_resolution=196, keyframe_selection="all", depth_source="uploaded",
                    depth_correction="tilt_metric", denoise=False)
    frames = [Frame(f"k{i}", 0.5 * i, images[i], K1, T[i], d[i], np.ones_like(d[i])) for i in range(6)]
    sm = build_submap("s", frames, cfg, UploadedDepth(), SiftMatcher())
    common = submap_summary(sm)["depth_correction"]["common"]
    assert common["reason"] == "ok" and common["scale_only"], common
    assert abs(float(np.mean(np.log(sm.frame_scales))) + np.log(1.07)) < 0.01
    T_rot = T.copy()
    T_rot[:, :3, 3] = T[0, :3, 3] + 0.002 * (T[:, :3, 3] - T[0, :3, 3]) / max(
        float(np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3])), 1e-9)
    frames = [Frame(f"k{i}", 0.5 * i, images[i], K1, T_rot[i], d[i], np.ones_like(d[i])) for i in range(6)]
    sm = build_submap("s", frames, cfg, UploadedDepth(), SiftMatcher())
    assert submap_summary(sm)["depth_correction"]["common"]["reason"] != "ok"
    assert abs(float(np.mean(np.log(sm.frame_scales)))) < 0.01


@pytest.mark.parametrize("offset", [0.3, 0.8])
def test_batched_transfers_equal_the_per_pair_ones(views: tuple, offset: float) -> None:
    """The fit's batched transfer of all pairs (the correction evaluated at the samples only, the samples that
    cannot land left out) gives, pair by pair, the residuals of ``consistency.transfer_depth`` on the corrected
    images; ``offset`` 0.8 is beyond ``REACH_LOG`` (the fallback to every sample)."""
    from scarf_service.engine import depth_correction as dc
    from scarf_service.engine.consistency import transfer_depth

    _, depth, K, T = views
    n = len(depth)
    rng = np.random.default_rng(3)
    theta = np.c_[rng.uniform(-offset, offset, n), rng.normal(0, 0.02, (n, 2))]
    valid = depth > 0
    stride = dc.sample_stride(H, W, dc.SAMPLES_PER_TRANSFER)
    tr = dc._Transfers(depth, valid, K, T, stride, "tilt")
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    res = tr.residuals(theta, pairs, 2, False, np.ones(n))
    corr = DepthCorrection(mode="tilt", log_scale=theta[:, 0], coeffs=theta[:, 1:], shift=np.zeros(n),
                           median_depth=np.ones(n), accepted=np.ones(n, bool), reason="ok")
    dcorr = corr.apply(depth)
    for q, (i, j) in enumerate(pairs):
        ref = transfer_depth(dcorr, valid & (dcorr > 0), K, T, i, j, stride=stride)
        got = res.r[res.q == q]
        assert len(got) == len(ref.rho), (i, j)
        np.testing.assert_allclose(got, ref.rho, atol=1e-9)
    assert len(tr.layout(pairs, reach=True).q) < len(tr.layout(pairs, reach=False).q)


def test_frame_scales_are_solved_again_after_the_correction(wide_views: tuple) -> None:
    """After an accepted correction the frame scales are solved again on the corrected depth (the first solve
    saw each frame's tilt at its matched pixels): the record says so, the result is not further from the exact
    depth than without it, and a rebuild still starts from the uploaded depth."""
    from scarf_service.engine.matching.sift import SiftMatcher
    from scarf_service.engine.resize import resize_depth

    images, D, _, T = wide_views
    d = _noisy(D, _tilted(D, TILT) * np.exp(np.array([0.02, -0.03, 0.01, 0.0, 0.03, -0.02]))[:, None, None],
               seed=7)
    frames = [Frame(f"k{i}", 0.5 * i, images[i], K1, T[i], d[i], np.ones_like(d[i])) for i in range(6)]
    # (denoise off: the round trip checked at the end is the scales' and the correction's undo; smoothing is not undone)
    cfg = MapConfig(batch_size=6, processing_resolution=196, keyframe_selection="all", depth_source="uploaded",
                    depth_correction="tilt", denoise=False)
    sm = build_submap("s", frames, cfg, UploadedDepth(), SiftMatcher())
    off = build_submap("s", frames, cfg.model_copy(update={"frame_scale_resolve": False}), UploadedDepth(),
                       SiftMatcher())
    s, s_off = submap_summary(sm), submap_summary(off)
    assert s["depth_correction"]["applied"] and s_off["frame_resolve"] is None
    fr = s["frame_resolve"]
    assert fr is not None and len(fr["scales"]) == 6 and isinstance(fr["applied"], bool)
    size = sm.depth.shape[1:][::-1]
    gt = np.stack([resize_depth(x, size) for x in D])
    assert _log_error(sm.depth, gt).mean() <= 1.05 * _log_error(off.depth, gt).mean()
    pred = stored_prediction(sm)
    raw = np.stack([resize_depth(x, size) for x in d])
    ok = (pred.depth > 0) & (raw > 0)
    assert np.median(np.abs(np.log(pred.depth[ok] / raw[ok]))) < 2e-3


# --- the per-frame grid field after the tilt (mode tilt_metric_grid) -----------------------------------------------


def _smooth_warp(seed: int, rms: float = 0.015) -> np.ndarray:
    """A multiplicative smooth warp per frame (6, H, W): two cosines of about one cycle per image, RMS ``rms``, the
    mean over the frames removed (the relative part, which transfers observe)."""
    x, y = _xy()
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.6, 1.2, (6, 2)) * np.pi
    th, ph = rng.uniform(0, 2 * np.pi, (6, 2)), rng.uniform(0, 2 * np.pi, (6, 2))
    w = sum(np.cos((f[:, t] * np.cos(th[:, t]))[:, None, None] * x + (f[:, t] * np.sin(th[:, t]))[:, None, None] * y
                   + ph[:, t, None, None]) for t in range(2))
    w = w - w.mean(axis=0, keepdims=True)
    w *= rms / np.sqrt(np.mean(w ** 2))
    return 1.0 + w


def test_a_smooth_warp_beyond_a_tilt_is_corrected_by_the_grid(views: tuple) -> None:
    _, D, K, T = views
    d = _noisy(D, _smooth_warp(7), seed=4, noise=0.002)
    c = fit_depth_correction(d, d > 0, K, T, "tilt_metric_grid")
    assert c.mode == "grid" and c.applied, c.reason
    assert "tilt" in c.diagnostics and c.diagnostics["tilt"]["reason"] != "ok"
    assert c.accepted.sum() >= 4
    before, after = _log_error(d, D), _log_error(c.apply(d), D)
    assert after.mean() < 0.7 * before.mean()
    assert c.residual_after < 0.5 * c.residual_before


def test_the_grid_leaves_exact_and_noisy_depth_alone(views: tuple) -> None:
    _, D, K, T = views
    for d in (D, _noisy(D, np.ones_like(D), seed=3, noise=0.008)):
        c = fit_depth_correction(d, d > 0, K, T, "tilt_metric_grid")
        assert not c.applied, c.reason
        assert "grid:" in c.reason and "tilt:" in c.reason


def test_a_tilt_is_left_to_the_tilt_stage(views: tuple) -> None:
    _, D, K, T = views
    d = _noisy(D, _tilted(D, TILT))
    c = fit_depth_correction(d, d > 0, K, T, "tilt_metric_grid")
    assert c.applied and c.mode == "tilt_metric"
    assert c.diagnostics["grid"]["reason"].startswith("the tilt stage corrected")


def test_grid_apply_undo_and_summary_round_trip(views: tuple) -> None:
    _, D, _, _ = views
    rng = np.random.default_rng(0)
    c = DepthCorrection(mode="grid", log_scale=np.full(6, 0.01), coeffs=rng.normal(0, 0.01, (6, 20)),
                        shift=np.zeros(6), median_depth=np.full(6, 2.0), accepted=np.ones(6, bool), reason="ok")
    d = c.apply(D, with_scale=False)
    np.testing.assert_allclose(c.undo(d.astype(np.float64)), np.where(D > 0, D, 0), rtol=1e-5, atol=1e-5)
    again = DepthCorrection.from_summary(c.summary())
    np.testing.assert_allclose(again.apply(D), c.apply(D))
    # the hats interpolate the nodes: at a corner pixel the field is the corner node's
    assert abs(np.log(c.field(H, W)[0, 0, 0]) - c.coeffs[0, 0]) < 1e-12


def test_the_grid_is_not_fitted_without_data(views: tuple) -> None:
    _, D, K, T = views
    c = fit_depth_correction(D[:2], D[:2] > 0, K[:2], T[:2], "tilt_metric_grid")
    assert not c.applied and c.reason == "too few frames or too little valid depth" and "tilt" not in c.diagnostics
