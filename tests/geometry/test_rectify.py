"""Rectification against exact renderings of the analytic scene (fisheye and radial-tangential)."""

from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import cv2
import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, look_at
from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.camera import Camera, scale_intrinsics
from scarf_service.geometry.distortion import project, unproject, unproject_valid
from scarf_service.geometry.projection import pixel_grid
from scarf_service.geometry.rectify import (
    DEFAULT_FISHEYE_HFOV_DEG,
    Rectifier,
    build_maps,
    rectified_camera,
)
from scarf_service.geometry.se3 import transform_points

POSE = look_at(np.array([0.3, -0.2, -1.0]), np.array([0.0, 0.5, 1.0]))
FISHEYE = Camera("fisheye", 400, 300, 140.0, 140.0, 199.5, 149.5, (0.02, -0.005, 0.001, -0.0002))
OPENCV = Camera("opencv", 320, 240, 250.0, 250.0, 160.0, 120.0, (-0.3, 0.1, 1e-3, -1e-3, -0.02))
TARGET = {"fisheye": {"fov_deg": 90.0, "size": (320, 240)}, "opencv": {}}


@cache
def _render_source(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Exact rendering of ``cam``'s image and z-depth: one ray per pixel through ``unproject``."""
    u, v = pixel_grid(cam.height, cam.width, np.float64)
    rays, ok = unproject_valid(cam, np.c_[u.ravel(), v.ravel()])
    assert ok.all()
    img, z = default_room(0).render_rays(rays, POSE, (cam.height, cam.width))
    return img, z


@cache
def _render_pinhole(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    return default_room(0).render(cam.K, cam.width, cam.height, POSE)


@pytest.mark.parametrize("cam", [FISHEYE, OPENCV], ids=["fisheye", "opencv"])
def test_rectified_image_matches_pinhole_rendering(cam: Camera) -> None:
    img, z = _render_source(cam)
    conf = np.random.default_rng(0).uniform(0.5, 2.0, size=z.shape).astype(np.float32)
    out = Rectifier().rectify(cam, img, z, conf, **TARGET[cam.model])
    pin = out.camera
    assert pin.model == "pinhole" and out.image.shape == (pin.height, pin.width, 3)
    assert out.image.dtype == np.uint8 and out.depth.dtype == np.float32
    np.testing.assert_array_equal(out.K, pin.K)
    ref_img, ref_z = _render_pinhole(pin)  # same pose: rectification does not move the camera
    valid = out.valid & (ref_z > 0)
    assert valid.mean() > 0.95
    # Photometric: small against the pixel values, and far below a naive resize of the distorted image.
    err = np.abs(out.image.astype(np.float64) - ref_img).mean(-1)[valid]
    naive = cv2.resize(img, (pin.width, pin.height), interpolation=cv2.INTER_LINEAR)
    err_naive = np.abs(naive.astype(np.float64) - ref_img).mean(-1)[valid]
    assert np.median(err) < 0.4 * np.median(err_naive)
    assert np.median(err) < 15.0  # of 255, on a texture of 2 cm hard-edged cells (resampling blur)
    # The remaining error is blur, not misalignment: a source principal point off by ±0.25 px is worse.
    for dx in (-0.25, 0.25):
        m = build_maps(dataclasses.replace(cam, cx=cam.cx + dx), pin)
        shifted = cv2.remap(img, m.linear[0], m.linear[1], cv2.INTER_LINEAR)
        err_shift = np.abs(shifted.astype(np.float64) - ref_img).mean(-1)[valid & m.valid]
        assert err.mean() < err_shift.mean() - 0.3
    # Depth: nearest neighbour keeps camera-frame z; against the exact pinhole depth it differs only by
    # the surface slope within half a source pixel.
    rel = np.abs(out.depth - ref_z)[valid] / ref_z[valid]
    assert np.median(rel) < 3e-3 and np.quantile(rel, 0.95) < 2e-2
    # Depth is never blended: every rectified depth is one of the source depths, with its confidence.
    m = build_maps(cam, pin)
    ui = np.rint(m.source_uv[..., 0]).astype(int)
    vi = np.rint(m.source_uv[..., 1]).astype(int)
    same = out.depth[out.valid] == z[vi[out.valid], ui[out.valid]]
    assert same.mean() > 0.999  # exceptions: exact rounding ties of the float32 map
    same_c = out.confidence[out.valid] == conf[vi[out.valid], ui[out.valid]]
    np.testing.assert_array_equal(same_c, same)
    assert np.all(out.depth[~out.valid] == 0) and np.all(out.image[~out.valid] == 0)
    # Views (BGR->RGB flips) and other confidence dtypes are accepted.
    flipped = Rectifier().rectify(cam, img[..., ::-1], z, conf.astype(np.float64), **TARGET[cam.model])
    np.testing.assert_array_equal(flipped.image, out.image[..., ::-1])
    np.testing.assert_array_equal(flipped.confidence, out.confidence)


@pytest.mark.parametrize("cam", [FISHEYE, OPENCV], ids=["fisheye", "opencv"])
def test_rectification_geometry_is_exact(cam: Camera) -> None:
    pin = rectified_camera(cam, **TARGET[cam.model])
    u, v = pixel_grid(pin.height, pin.width, np.float64)
    grid = np.c_[u.ravel(), v.ravel()]
    rays = unproject(pin, grid)
    uv_src, ok = project(cam, rays)
    assert ok.all()
    # rectified pixel -> ray -> source pixel -> ray -> rectified pixel
    back, ok2 = project(pin, unproject(cam, uv_src))
    assert ok2.all()
    np.testing.assert_allclose(back, grid, atol=1e-6)
    # The rectified depth, back-projected along the source pixel it came from, is the exact 3-D point
    # on the scene's surface in the same camera frame (depth stays camera z, the pose is unchanged).
    img, z = _render_source(cam)
    out = Rectifier().rectify(cam, img, z, **TARGET[cam.model])
    m = build_maps(cam, pin)
    uv_near = np.rint(m.source_uv[out.valid]).astype(np.float64)
    r = unproject(cam, uv_near)
    p_cam = r * (out.depth[out.valid] / r[:, 2])[:, None]
    assert np.abs(default_room(0).distance_to_surface(transform_points(POSE, p_cam))).max() < 1e-5
    # The real remap path samples where the geometry says: remap an image of source coordinates.
    coords = np.dstack([*pixel_grid(cam.height, cam.width, np.float32), np.zeros((cam.height, cam.width),
                                                                                  np.float32)])
    sampled = Rectifier().rectify(cam, coords, **TARGET[cam.model])
    want = uv_src.reshape(pin.height, pin.width, 2)
    inner = sampled.valid
    assert np.abs(sampled.image[..., :2][inner] - want[inner]).max() < 1.0 / 32  # fixed-point maps


def test_pinhole_passthrough_is_untouched() -> None:
    cam = Camera("pinhole", 320, 240, 250.0, 250.0, 160.0, 120.0)
    img, z = _render_pinhole(cam)
    conf = np.ones_like(z)
    rect = Rectifier()
    out = rect.rectify(cam, img, z, conf)
    assert out.image is img and out.depth is z and out.confidence is conf
    assert out.camera is cam and rect.builds == 0 and out.valid.all()
    # An opencv camera with zero coefficients is a pinhole too.
    zero = Camera("opencv", 320, 240, 250.0, 250.0, 160.0, 120.0, (0.0,) * 4)
    out = rect.rectify(zero, img, z)
    assert out.image is img and out.camera.model == "pinhole" and rect.builds == 0
    # Asking for another size resamples (a resize, consistent with scale_intrinsics).
    half = rect.rectify(cam, img, z, size=(160, 120))
    np.testing.assert_allclose(half.K, scale_intrinsics(cam.K, 0.5, 0.5))
    _, ref_z = _render_pinhole(half.camera)
    rel = np.abs(half.depth - ref_z)[ref_z > 0] / ref_z[ref_z > 0]
    assert np.median(rel) < 3e-3


def test_rectified_camera_defaults_and_errors() -> None:
    fe = rectified_camera(FISHEYE)
    assert (fe.model, fe.width, fe.height) == ("pinhole", FISHEYE.width, FISHEYE.height)
    assert np.degrees(2 * np.arctan((fe.width / 2) / fe.fx)) == pytest.approx(DEFAULT_FISHEYE_HFOV_DEG)
    assert fe.fx == fe.fy and (fe.cx, fe.cy) == ((fe.width - 1) / 2, (fe.height - 1) / 2)
    oc = rectified_camera(OPENCV)
    assert (oc.fx, oc.fy, oc.cx, oc.cy, oc.width, oc.height) == (250.0, 250.0, 160.0, 120.0, 320, 240)
    pin = Camera("pinhole", 64, 48, 50.0, 50.0, 32.0, 24.0)
    assert rectified_camera(pin) is pin
    wide = rectified_camera(OPENCV, fov_deg=60.0, size=(100, 50))
    assert wide.width == 100 and wide.fx == pytest.approx(50.0 / np.tan(np.radians(30.0)))
    with pytest.raises(GeometryError, match="field of view"):
        rectified_camera(FISHEYE, fov_deg=180.0)
    narrow = Camera("fisheye", 400, 300, 140.0, 140.0, 199.5, 149.5, (-0.3, 0.0, 0.0, 0.0))  # folds at 60°
    with pytest.raises(GeometryError, match="valid angle"):
        rectified_camera(narrow, fov_deg=170.0)
    assert rectified_camera(narrow).fx == fe.fx  # the default 90° view fits (51° to the corner)
    with pytest.raises(GeometryError, match="size"):
        rectified_camera(OPENCV, size=(0, 10))
    rect = Rectifier()
    with pytest.raises(InvalidInputError, match="image"):
        rect.rectify(OPENCV, np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InvalidInputError, match="depth"):
        rect.rectify(OPENCV, np.zeros((240, 320, 3), np.uint8), np.zeros((10, 10), np.float32))


def test_map_cache_is_bounded_lru_and_thread_safe() -> None:
    img = np.zeros((FISHEYE.height, FISHEYE.width, 3), np.uint8)
    rect = Rectifier(cache_size=2)
    a = rect.maps(FISHEYE, 90.0, (64, 48))
    assert rect.maps(FISHEYE, 90.0, (64, 48)) is a and rect.builds == 1
    rect.maps(FISHEYE, 80.0, (64, 48))
    rect.maps(FISHEYE, 90.0, (64, 48))  # touch: now most recent
    rect.maps(FISHEYE, 70.0, (64, 48))  # evicts 80
    assert rect.builds == 3
    assert rect.maps(FISHEYE, 90.0, (64, 48)) is a
    rect.maps(FISHEYE, 80.0, (64, 48))
    assert rect.builds == 4
    # Concurrent callers get correct, identical results; the cache never exceeds its bound.
    rect = Rectifier(cache_size=3)
    img, z = _render_source(FISHEYE)
    barrier = threading.Barrier(4)

    def work(k: int) -> np.ndarray:
        barrier.wait()
        return rect.rectify(FISHEYE, img, z, fov_deg=90.0 - 5 * (k % 2), size=(80, 60)).image

    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(work, range(8)))
    for k in range(2, 8):
        np.testing.assert_array_equal(outs[k], outs[k % 2])
    assert 2 <= rect.builds <= 8 and len(rect._cache) <= 3
