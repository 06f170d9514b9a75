"""GFM depth-error and pose-drift simulators: reproducible, with the documented statistics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from scarf_service.datasets.synthetic import SyntheticDataset, layout_trajectory
from scarf_service.errors import InvalidInputError
from scarf_service.sim.drift import simulate_drift
from scarf_service.sim.gfm import batch_multiplier, simulate_gfm_depth


@pytest.fixture(scope="module")
def depth_gt() -> np.ndarray:
    ds = SyntheticDataset("room", frames=24, width=80, height=60, seed=1)
    D = np.stack([ds.world.render_depth(ds.camera.K, 80, 60, T) for T in ds.poses_gt[::4]])
    D[0, :5, :5] = 0.0  # some invalid pixels
    return D


def _residual_error(d: np.ndarray, D: np.ndarray) -> np.ndarray:
    """|relative error| after removing each frame's median scale; nan where invalid."""
    v = D > 0
    r = np.where(v, d / np.where(v, D, 1.0), np.nan)
    s = np.nanmedian(r.reshape(len(D), -1), axis=1)
    return np.abs(r / s[:, None, None] - 1.0)


def test_gfm_is_reproducible_and_keeps_invalid(depth_gt: np.ndarray) -> None:
    a = simulate_gfm_depth(depth_gt, seed=7)
    b = simulate_gfm_depth(depth_gt, seed=7)
    c = simulate_gfm_depth(depth_gt, seed=8)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    d, conf = a
    assert d.shape == depth_gt.shape and d.dtype == np.float32 and conf.dtype == np.float32
    assert np.all(d[0, :5, :5] == 0) and np.all(conf[0, :5, :5] == 0)
    assert np.all(conf[d > 0] > 0)


def test_gfm_error_grows_as_the_batch_shrinks(depth_gt: np.ndarray) -> None:
    assert batch_multiplier(6) == 1.0
    assert batch_multiplier(1) > batch_multiplier(2) > 1.0 > batch_multiplier(11)
    v = depth_gt > 0
    err = {}
    for b in (1, 3, 6, 11):
        d, _ = simulate_gfm_depth(depth_gt, seed=0, batch_size=b)
        err[b] = float(np.mean(np.abs(d[v] / depth_gt[v] - 1)))
    assert err[1] > err[3] > err[6] > err[11]
    assert 0.01 < err[6] < 0.1  # a few percent at the default levels (scale 5 %, distortion 2 %, noise 1 %)


def test_gfm_confidence_correlates_negatively_with_error(depth_gt: np.ndarray) -> None:
    d, conf = simulate_gfm_depth(depth_gt, seed=3)
    e = _residual_error(d, depth_gt)
    v = depth_gt > 0
    rho = spearmanr(conf[v], e[v])[0]
    assert rho < -0.3
    q = np.quantile(conf[v], [0.25, 0.75])
    assert np.mean(e[v][conf[v] <= q[0]]) > 2 * np.mean(e[v][conf[v] > q[1]])


def test_gfm_flying_pixels_sit_at_depth_edges(depth_gt: np.ndarray) -> None:
    clean = dict(scale_sigma=0.0, distortion=0.0, noise=0.0)
    d_fly, conf = simulate_gfm_depth(depth_gt, seed=1, flying=1.0, **clean)
    d_none, _ = simulate_gfm_depth(depth_gt, seed=1, flying=0.0, **clean)
    np.testing.assert_allclose(d_none, depth_gt, rtol=1e-6)  # all levels off: exact depth
    moved = np.abs(d_fly - depth_gt) > 1e-3
    assert moved.any()
    hi = depth_gt.copy()  # 3x3 max / min of the valid depth (np.roll wraps: a superset at borders)
    lo = np.where(depth_gt > 0, depth_gt, np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            nb = np.roll(np.roll(depth_gt, dy, 1), dx, 2)
            hi = np.maximum(hi, nb)
            lo = np.minimum(lo, np.where(nb > 0, nb, np.inf))
    jump = hi > lo * np.exp(0.1)  # a > 10 % depth step inside the pixel's 3x3 window
    assert np.all(jump[moved])
    assert np.median(conf[moved]) < 0.5 * np.median(conf[~moved & (depth_gt > 0)])
    with pytest.raises(InvalidInputError):
        simulate_gfm_depth(depth_gt, seed=0, noise=-1.0)


def test_drift_is_seeded_and_grows_with_distance() -> None:
    T = layout_trajectory("corridor", 300)
    a = simulate_drift(T, seed=5, trans_sigma=0.02, yaw_sigma=0.005)
    np.testing.assert_array_equal(a, simulate_drift(T, seed=5, trans_sigma=0.02, yaw_sigma=0.005))
    assert not np.array_equal(a, simulate_drift(T, seed=6, trans_sigma=0.02, yaw_sigma=0.005))
    np.testing.assert_array_equal(a[0], T[0])
    R = a[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
    # statistics over seeds: the error after the loop is far larger than after the first metres
    drifted = np.stack([simulate_drift(T, seed=s, trans_sigma=0.02) for s in range(40)])
    errs = np.linalg.norm(drifted[:, :, :3, 3] - T[None, :, :3, 3], axis=2)
    early, late = np.sqrt(np.mean(errs[:, 10] ** 2)), np.sqrt(np.mean(errs[:, -1] ** 2))
    assert late > 3 * early
    zero = simulate_drift(T, seed=1, trans_sigma=0.0, yaw_sigma=0.0)
    np.testing.assert_allclose(zero, T, atol=1e-12)
    # pure translation random walk: per-axis variance = trans_sigma² · distance
    dist = np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))
    rw = np.array([simulate_drift(T, seed=s, trans_sigma=0.02, yaw_sigma=0.0)[-1, :3, 3] - T[-1, :3, 3]
                   for s in range(200)])
    assert np.std(rw) == pytest.approx(0.02 * np.sqrt(dist), rel=0.15)
