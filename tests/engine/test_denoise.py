"""engine.denoise: per-frame noise measurement, edge-preserving plane-fit smoothing, gross errors, the gate."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.config import MapConfig
from scarf_service.engine.denoise import denoise_depth, pixel_noise
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.filtering import speckles
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap
from scarf_service.engine.types import Frame
from scarf_service.errors import InvalidInputError

H, W = 120, 160
STEP_U = 96


def stepped_planes(n: int = 3) -> np.ndarray:
    """(n, H, W) metres: a slanted plane (inverse depth affine in the pixel, 2-3 m) left of column STEP_U and a
    fronto-parallel plane at 1.5 m right of it (a depth edge)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    D = 1.0 / (0.35 + 0.0008 * u + 0.0005 * v)
    D[:, STEP_U:] = 1.5
    return np.stack([D] * n)


def test_exact_depth_is_left_bit_for_bit() -> None:
    D = stepped_planes().astype(np.float32)
    valid = np.ones(D.shape, bool)
    valid[0, 10:20, 10:30] = False
    r = denoise_depth(D, valid)
    assert not r.applied.any() and np.all(r.noise < 1e-4)
    np.testing.assert_array_equal(r.depth, D)
    np.testing.assert_array_equal(r.valid, valid)


def test_noise_is_measured_and_removed_without_crossing_the_edge() -> None:
    rng = np.random.default_rng(0)
    D = stepped_planes()
    d = (D * (1.0 + 0.01 * rng.standard_normal(D.shape))).astype(np.float32)
    r = denoise_depth(d, d > 0)
    np.testing.assert_allclose(r.noise, 0.01, rtol=0.1)
    assert r.applied.all() and r.smoothed.min() > 0.98
    e_in = np.abs(d / D - 1.0)
    e_out = np.abs(r.depth / D - 1.0)[r.valid]
    assert np.sqrt(np.mean(e_out ** 2)) < 0.35 * np.sqrt(np.mean(e_in ** 2))
    # the two columns either side of the edge keep their own surface: no fit reaches across the 1.5 m / 2+ m step
    for col in (STEP_U - 1, STEP_U):
        rel = np.abs(r.depth[:, :, col] / D[:, :, col] - 1.0)[r.valid[:, :, col]]
        assert np.max(rel) < 0.05


def test_denoised_depth_is_below_the_gate_again() -> None:
    """A rebuild starts from the stored (denoised) depth: it is not smoothed a second time."""
    rng = np.random.default_rng(5)
    D = stepped_planes()
    for sigma in (0.005, 0.02):
        d = (D * (1.0 + sigma * rng.standard_normal(D.shape))).astype(np.float32)
        r = denoise_depth(d, d > 0)
        again = denoise_depth(r.depth, r.valid)
        assert r.applied.all() and not again.applied.any() and np.all(again.noise < 0.2 * sigma)


def test_gross_errors_that_survive_the_speckle_filter_are_dropped() -> None:
    rng = np.random.default_rng(1)
    D = stepped_planes()
    d = D * (1.0 + 0.01 * rng.standard_normal(D.shape))
    bad = np.zeros(D.shape, bool)
    for dv in (0, 1):  # 2 x 2 blocks 30 % off: each pixel agrees with 3 neighbours, so they are no speckles
        for du in (0, 1):
            bad[:, 30 + dv:90:12, 20 + du:80:12] = True
    d = np.where(bad, d * 1.3, d).astype(np.float32)
    valid = (d > 0) & ~speckles(d, d > 0)
    assert np.all(valid[bad])
    r = denoise_depth(d, valid)
    assert not r.valid[bad].any()
    assert r.dropped.max() < bad[0].mean() + 0.002  # next to nothing else


def test_low_noise_is_below_the_gate() -> None:
    rng = np.random.default_rng(2)
    D = stepped_planes()
    d = (D * (1.0 + 0.001 * rng.standard_normal(D.shape))).astype(np.float32)
    np.testing.assert_allclose(pixel_noise(d, d > 0), 0.001, rtol=0.15)
    r = denoise_depth(d, d > 0, min_noise=0.003)
    assert not r.applied.any()
    np.testing.assert_array_equal(r.depth, d)


def test_invalid_pixels_stay_invalid_and_bad_input_is_refused() -> None:
    rng = np.random.default_rng(3)
    D = stepped_planes(2)
    d = (D * (1.0 + 0.01 * rng.standard_normal(D.shape))).astype(np.float32)
    valid = rng.uniform(size=D.shape) > 0.2
    r = denoise_depth(d, valid)
    assert not r.valid[~valid].any()
    np.testing.assert_array_equal(r.depth[~valid], d[~valid])
    with pytest.raises(InvalidInputError):
        denoise_depth(d, valid[0])
    with pytest.raises(InvalidInputError):
        denoise_depth(d, valid, radius=0)


def test_pipeline_records_and_applies_the_stage() -> None:
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    scene = default_room(seed=2)
    rng = np.random.default_rng(4)
    frames = []
    for i, T in enumerate(orbit_trajectory(4, radius=1.0, arc_deg=20.0)):
        img, depth = scene.render(K, W, H, T)
        noisy = depth * (1.0 + 0.01 * rng.standard_normal(depth.shape))
        frames.append(Frame(keyframe_id=f"kf{i}", timestamp=0.5 * i, image=img, K=K, T_world_cam=T,
                            depth=np.where(depth > 0, noisy, 0.0).astype(np.float32)))
    errs = {}
    for on in (True, False):
        cfg = MapConfig(processing_resolution=168, denoise=on, frame_scale_opt=False)
        sm = build_submap("sm0", frames, cfg, UploadedDepth(), SiftMatcher())
        errs[on] = float(np.mean(scene.distance_to_surface(sm.world_points())))
        if on:
            dn = sm.diagnostics["denoise"]
            assert all(dn["applied"]) and all(0.008 < x < 0.012 for x in dn["noise"])
            assert "denoise" in sm.timings
        else:
            assert "denoise" not in sm.diagnostics
    assert errs[True] < 0.6 * errs[False]
