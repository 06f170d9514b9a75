"""Confidence/range filter and back-projection of kept pixels (method step 4)."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.filtering import backproject_valid, confidence_threshold, filter_depth
from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.projection import backproject_depth


def test_threshold_matches_numpy_percentile_over_positive_finite_values() -> None:
    rng = np.random.default_rng(0)
    conf = rng.uniform(0.0, 5.0, (3, 20, 30)).astype(np.float32)
    conf[0, :5] = 0.0
    conf[1, 0, :4] = [np.nan, np.inf, -np.inf, -1.0]
    pool = conf[np.isfinite(conf) & (conf > 0)]
    for p in (1.0, 25.0, 50.0, 99.5):
        assert confidence_threshold(conf, p) == pytest.approx(float(np.percentile(pool, p)), rel=1e-6)


def test_threshold_edge_cases() -> None:
    assert confidence_threshold(np.zeros((2, 3, 3)), 25.0) == float("inf")
    assert confidence_threshold(np.full((1, 2, 2), np.nan), 25.0) == float("inf")
    assert confidence_threshold(np.ones((1, 2, 2)), 0.0) == 0.0
    # constant (uninformative) confidence, e.g. uploaded depth: nothing to rank, everything positive kept
    assert confidence_threshold(np.full((1, 3, 3), 3.0), 25.0) == 0.0
    assert filter_depth(np.ones((1, 3, 3)), np.full((1, 3, 3), 3.0)).all()
    with pytest.raises(InvalidInputError):
        confidence_threshold(np.ones((2, 2)), 25.0)
    with pytest.raises(InvalidInputError):
        confidence_threshold(np.ones((1, 2, 2)), 100.0)


def test_filter_drops_exactly_the_documented_pixels() -> None:
    rng = np.random.default_rng(1)
    n, h, w = 2, 16, 25
    # distinct confidences 1..N*h*w: the 25th percentile sits between known ranks
    conf = (rng.permutation(n * h * w) + 1).astype(np.float32).reshape(n, h, w)
    depth = rng.uniform(0.5, 8.0, (n, h, w)).astype(np.float32)
    depth[0, 0, :3] = [0.0, -1.0, np.nan]
    depth[1, 1, :2] = [np.inf, 7.9]
    conf[1, 2, 0] = np.nan
    sky = np.zeros((n, h, w), bool)
    sky[0, 5:7] = True
    thr = confidence_threshold(conf, 25.0)
    valid = filter_depth(depth, conf, percentile=25.0, d_max=6.0, sky=sky)
    with np.errstate(invalid="ignore"):
        expected = (np.isfinite(depth) & (depth > 0) & (depth <= 6.0) & np.isfinite(conf) & (conf > thr)
                    & ~sky)
    np.testing.assert_array_equal(valid, expected)
    assert valid.dtype == bool
    # about 75 % of the finite confidences exceed the 25th percentile
    assert abs(np.sum(np.isfinite(conf) & (conf > thr)) / np.isfinite(conf).sum() - 0.75) < 0.01
    assert not valid[0, 0, :3].any() and not valid[1, 1, :2].any()
    assert not valid[1, 2, 0] and not valid[0, 5:7].any()


def test_filter_without_range_or_sky_and_zero_confidence() -> None:
    depth = np.ones((1, 2, 2), np.float32) * 100.0
    conf = np.array([[[0.0, 1.0], [2.0, 3.0]]], np.float32)
    valid = filter_depth(depth, conf, percentile=0.0)
    np.testing.assert_array_equal(valid, [[[False, True], [True, True]]])
    assert not filter_depth(depth, np.zeros_like(conf)).any()


def test_filter_rejects_bad_input() -> None:
    depth = np.ones((1, 2, 3))
    conf = np.ones((1, 2, 3))
    with pytest.raises(InvalidInputError, match="confidence shape"):
        filter_depth(depth, np.ones((1, 3, 3)))
    with pytest.raises(InvalidInputError, match="sky"):
        filter_depth(depth, conf, sky=np.zeros((1, 3, 3), bool))
    with pytest.raises(InvalidInputError, match="d_max"):
        filter_depth(depth, conf, d_max=-1.0)
    with pytest.raises(InvalidInputError, match="d_max"):
        filter_depth(depth, conf, d_max=float("nan"))
    with pytest.raises(InvalidInputError, match="depth"):
        filter_depth(np.ones((2, 3)), np.ones((2, 3)))


def test_backproject_valid_equals_dense_backprojection_and_lies_on_the_scene() -> None:
    scene = default_room(0)
    T = orbit_trajectory(3, radius=1.0, arc_deg=30.0)
    w, h = 64, 48
    K1 = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
    depth = np.stack([scene.render(K1, w, h, T[k])[1] for k in range(3)])
    K = np.repeat(K1[None], 3, axis=0)
    valid = depth > 0
    valid[1, ::2] = False
    pts, flat = backproject_valid(depth, valid, K, T)
    assert pts.dtype == np.float32 and pts.shape == (int(valid.sum()), 3)
    np.testing.assert_array_equal(flat, np.flatnonzero(valid))
    cam = backproject_depth(depth, K).astype(np.float64)
    world = np.einsum("nij,nhwj->nhwi", T[:, :3, :3], cam) + T[:, None, None, :3, 3]
    np.testing.assert_allclose(pts, world.reshape(-1, 3)[flat], atol=1e-5)
    assert np.max(scene.distance_to_surface(pts.astype(np.float64))) < 1e-4


def test_backproject_valid_rejects_bad_input() -> None:
    depth = np.ones((2, 4, 5), np.float32)
    K = np.repeat(np.eye(3)[None], 2, axis=0)
    T = np.repeat(np.eye(4)[None], 2, axis=0)
    with pytest.raises(InvalidInputError):
        backproject_valid(depth, np.ones((2, 4, 4), bool), K, T)
    with pytest.raises(InvalidInputError):
        backproject_valid(depth, depth > 0, K[:1], T)
    with pytest.raises(InvalidInputError):
        backproject_valid(depth, depth > 0, K, T[:1])
    bad = T.copy()
    bad[0, 0, 0] = 2.0
    with pytest.raises(GeometryError):
        backproject_valid(depth, depth > 0, K, bad)
    pts, flat = backproject_valid(depth, np.zeros_like(depth, bool), K, T)
    assert pts.shape == (0, 3) and flat.shape == (0,)
