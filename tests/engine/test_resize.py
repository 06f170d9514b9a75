"""Resize helpers: processing sizes, invalid-aware depth resizing, intrinsics consistency."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.engine.resize import (
    processing_size,
    resize_confidence,
    resize_depth,
    resize_image,
    resize_intrinsics,
)
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.projection import project_points


def test_processing_size_multiples_and_aspect() -> None:
    assert processing_size(640, 480, 504) == (504, 378)
    assert processing_size(480, 640, 504) == (378, 504)
    w, h = processing_size(1920, 1080, 504)
    assert w == 504 and h % 14 == 0 and abs(w / h - 16 / 9) < 0.05
    assert processing_size(640, 480, 252) == (252, 196)


def test_processing_size_no_upsampling_by_default() -> None:
    w, h = processing_size(320, 240, 504)
    assert w <= 320 and h <= 240 and w % 14 == 0 and h % 14 == 0
    assert (w, h) == (308, 238)
    assert processing_size(320, 240, 504, allow_upsample=True) == (504, 378)
    assert processing_size(10, 10, 504) == (14, 14)  # never below one multiple


def test_processing_size_rejects_bad_input() -> None:
    with pytest.raises(InvalidInputError):
        processing_size(0, 480, 504)
    with pytest.raises(InvalidInputError):
        processing_size(640, 480, 0)


def test_resize_image_shape_and_content() -> None:
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, 320:] = 200
    out = resize_image(img, (252, 196))
    assert out.shape == (196, 252, 3) and out.dtype == np.uint8
    assert out[:, :120].max() == 0 and out[:, 132:].min() == 200
    up = resize_image(img[:100, :100], (140, 140))
    assert up.shape == (140, 140, 3)
    with pytest.raises(InvalidInputError):
        resize_image(img[..., 0], (10, 10))


def test_resize_depth_never_blends_valid_with_invalid() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 2.0, (3, 480, 640)).astype(np.float32)
    depth[:, ::3, ::5] = 0.0
    depth[0, 5, 7] = np.nan
    values = set(np.unique(depth[np.isfinite(depth)]).tolist())
    out = resize_depth(depth, (252, 196))
    assert out.shape == (3, 196, 252) and out.dtype == np.float32
    assert np.isfinite(out).all()
    assert set(np.unique(out).tolist()) <= values | {0.0}
    single = resize_depth(depth[1], (320, 240))
    assert single.shape == (240, 320)
    # an exact 2x decimation samples pixel centres (odd source indices)
    np.testing.assert_array_equal(resize_depth(depth[1], (320, 240)), np.where(
        np.isfinite(depth[1]), depth[1], 0)[1::2, 1::2])


def test_resize_confidence_matches_depth_layout() -> None:
    conf = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = resize_confidence(conf, (8, 6))
    assert out.shape == (6, 8)
    np.testing.assert_array_equal(out[::2, ::2], conf)
    assert (resize_confidence(-conf, (2, 2)) == 0).all()


def test_resize_intrinsics_consistent_with_pixel_grid() -> None:
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    K2 = resize_intrinsics(K, (640, 480), (252, 196))
    pts = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0]])
    uv, _ = project_points(pts, K)
    uv2, _ = project_points(pts, K2)
    sx, sy = 252 / 640, 196 / 480
    np.testing.assert_allclose(uv2[:, 0], (uv[:, 0] + 0.5) * sx - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv2[:, 1], (uv[:, 1] + 0.5) * sy - 0.5, atol=1e-9)
    Kb = resize_intrinsics(np.stack([K, K]), (640, 480), (320, 240))
    assert Kb.shape == (2, 3, 3) and Kb[1, 0, 0] == pytest.approx(262.5)
