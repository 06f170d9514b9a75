"""Per-frame low-order depth correction (engine.depth_correction): a known tilt is found and removed, depth
without such an error is left alone, errors of another form are gated out, and the pipeline records and undoes
it."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.config import MapConfig
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.depth_correction import DepthCorrection, fit_depth_correction, pair_folds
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


def test_depth_without_such_an_error_is_left_alone(views: tuple) -> None:
    _, D, K, T = views
    exact = fit_depth_correction(D, D > 0, K, T, "tilt")
    assert not exact.applied and not exact.accepted.any()
    np.testing.assert_array_equal(exact.apply(D), np.where(D > 0, D, 0.0))
    noisy = _noisy(D, np.ones_like(D), seed=3, noise=0.008)
    c = fit_depth_correction(noisy, noisy > 0, K, T, "quadratic")
    assert not c.applied, c.reason
    assert np.all(np.abs(c.per_frame_gain) < 0.05)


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
