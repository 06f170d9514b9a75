"""Held-out depth-error models (``sim.depth_errors``): their statistics match their documented parameters."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import kurtosis, spearmanr

from scarf_service.sim.depth_errors import MODELS, batch_starts, corrupt_batches, depth_edges


def _step_scene(n: int = 40, h: int = 48, w: int = 64) -> np.ndarray:
    """A slanted wall with a box in front (a depth step) and a sky strip: (n, h, w) metres."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    D = 2.0 + 0.01 * u + 0.005 * v
    D[10:30, 20:40] = 1.0
    D[:3] = 0.0
    return np.broadcast_to(D, (n, h, w)).copy()


def _rel_error(d: np.ndarray, D: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = (D > 0) & (d > 0)
    return ok, np.abs(d / np.where(ok, D * scale[:, None, None], 1.0) - 1.0)


@pytest.mark.parametrize(("name", "sigma"), [("gfm_tilt", 0.03), ("uninformative", 0.05), ("affine_warp", 0.04),
                                             ("heavy_tail", 0.04)])
def test_true_scales_are_returned_with_their_sigma(name: str, sigma: float) -> None:
    D = _step_scene(n=400, h=12, w=16)
    d, c, truth = MODELS[name](D, 5)
    s = np.asarray(truth["scale"])
    assert s.shape == (400,) and d.shape == D.shape and c.shape == D.shape
    assert d.dtype == np.float32 and c.dtype == np.float32
    assert np.std(np.log(s)) == pytest.approx(sigma, rel=0.2)
    assert np.all(d[D == 0] == 0) and np.all(c[d == 0] == 0)
    # the injected scale explains the frame's depth: median ratio per frame ≈ s
    ratio = np.where((D > 0) & (d > 0), d / np.where(D > 0, D, 1), np.nan)
    med = np.nanmedian(ratio.reshape(400, -1), axis=1)
    assert np.corrcoef(np.log(med), np.log(s))[0, 1] > 0.8
    if name in ("uninformative", "heavy_tail"):  # no tilt, warp or shift: the median ratio is the scale
        assert np.all(np.abs(np.log(med / s)) < 0.006)


def test_uninformative_confidence_carries_no_information() -> None:
    D = _step_scene()
    d, c, truth = MODELS["uninformative"](D, 3)
    ok, e = _rel_error(d, D, np.asarray(truth["scale"]))
    if truth["confidence"] == "uniform":
        assert abs(spearmanr(c[ok], e[ok]).statistic) < 0.03
    out = np.asarray(truth["outliers"])
    assert 0.018 < out[D > 0].mean() < 0.032
    assert np.all(e[out & ok] > 0.1) and np.median(e[~out & ok]) < 0.01
    modes = {MODELS["uninformative"](D[:2], k)[2]["confidence"] for k in range(20)}
    assert modes == {"uniform", "constant"}


def test_affine_model_has_holes_of_the_stated_share() -> None:
    D = _step_scene(n=12)
    d, c, truth = MODELS["affine_warp"](D, 1)
    share = np.asarray(truth["hole_share"])
    assert np.all((share >= 0.05) & (share <= 0.15))
    holes = np.asarray(truth["holes"])
    np.testing.assert_allclose(holes.mean(axis=(1, 2)), share, atol=0.01)
    assert np.all(d[holes] == 0)
    assert np.all((np.asarray(truth["warp_rms"]) >= 0.01) & (np.asarray(truth["warp_rms"]) <= 0.02))
    ok, e = _rel_error(d, D, np.asarray(truth["scale"]))
    rho = spearmanr(c[ok], e[ok]).statistic
    assert -0.9 < rho < -0.3  # partly informative


def test_heavy_tail_noise_and_informative_confidence() -> None:
    D = _step_scene()
    d, c, truth = MODELS["heavy_tail"](D, 2)
    ok, e = _rel_error(d, D, np.asarray(truth["scale"]))
    assert kurtosis(np.asarray(truth["rel_error"])[ok]) > 5.0  # far heavier than Gaussian (0)
    assert spearmanr(c[ok], e[ok]).statistic < -0.6


def test_gfm_tilt_flying_pixels_sit_on_edges_with_low_confidence() -> None:
    D = _step_scene(n=6)
    edges = depth_edges(D)
    share = edges[0].mean()
    assert 0.01 < share < 0.05  # the box outline and the sky border, one pixel wide
    assert not edges[0, 20, 5] and not edges[0, 20, 30]  # a slanted plane is no edge
    d, c, truth = MODELS["gfm_tilt"](D, 0)
    assert truth["flying_share"] == pytest.approx(edges.mean())
    assert np.all(c[edges] <= 0.4) and np.all(c[~edges & (D > 0)] >= 0.9)
    lo, hi = 1.0 * 0.85, (2.0 + 0.01 * 63 + 0.005 * 47) * 1.15
    assert np.all((d[edges] > lo) & (d[edges] < hi))
    ab = np.asarray(truth["tilt"])
    assert ab.shape == (6, 2) and np.all(np.abs(ab) < 0.1)


def test_corrupt_batches_keeps_the_first_batch_of_a_shared_frame() -> None:
    assert batch_starts(21) == [0, 5, 10, 15]
    D = _step_scene(n=21, h=12, w=16)
    depth, _conf, scale, src = corrupt_batches(D, "heavy_tail", seed=4)
    assert src == [0] * 6 + [1] * 5 + [2] * 5 + [3] * 5
    d1, _, t1 = MODELS["heavy_tail"](D[5:11], np.random.default_rng([4, 1]))
    np.testing.assert_array_equal(depth[6:11], d1[1:])
    assert scale[5] != t1["scale"][0] and scale[6] == t1["scale"][1]
    again = corrupt_batches(D, "heavy_tail", seed=4)
    np.testing.assert_array_equal(again[0], depth)
