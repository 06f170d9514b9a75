"""Camera validation, intrinsics scaling against renderings at two sizes, pinhole projection helpers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, look_at
from scarf_service.errors import CameraModelError, GeometryError
from scarf_service.geometry.camera import Camera, scale_intrinsics
from scarf_service.geometry.distortion import (
    max_valid_angle,
    max_valid_radius2,
    project,
    unproject,
    unproject_valid,
)
from scarf_service.geometry.projection import (
    backproject_depth,
    pixel_grid,
    project_points,
    sample_nearest,
    unproject_pixels,
)
from scarf_service.geometry.se3 import transform_points

K = np.array([[120.0, 0.0, 79.5], [0.0, 118.0, 60.2], [0.0, 0.0, 1.0]])
W, H = 160, 120
POSE = look_at(np.array([0.2, -0.3, -1.2]), np.array([0.0, 0.6, 1.0]))


def test_camera_accepts_valid_models() -> None:
    cams = [
        Camera("pinhole", 640, 480, 500.0, 500.0, 320.0, 240.0),
        Camera("opencv", 640, 480, 500.0, 500.0, 320.0, 240.0, (0.1, -0.2, 1e-3, 1e-3)),
        Camera("opencv", 640, 480, 500.0, 500.0, 320.0, 240.0, [0.1, -0.2, 1e-3, 1e-3, 0.01]),
        Camera("fisheye", 640, 480, 250.0, 250.0, 320.0, 240.0, (0.01, 0.0, 0.0, 0.0)),
    ]
    for c in cams:
        assert Camera.from_dict(c.to_dict()) == c
        assert hash(Camera.from_dict(c.to_dict())) == hash(c)
        assert isinstance(c.distortion, tuple)
        np.testing.assert_array_equal(c.K, [[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]])
    assert [c.is_pinhole for c in cams] == [True, False, False, False]
    assert Camera("opencv", 4, 4, 1.0, 1.0, 1.0, 1.0, (0.0,) * 5).is_pinhole
    # A fisheye with zero coefficients is the equidistant model, not a pinhole.
    assert not Camera("fisheye", 4, 4, 1.0, 1.0, 1.0, 1.0, (0.0,) * 4).is_pinhole
    p = Camera.pinhole(K, W, H)
    assert (p.model, p.fx, p.fy, p.cx, p.cy) == ("pinhole", 120.0, 118.0, 79.5, 60.2)
    c = Camera("pinhole", 64.0, np.int64(48), 50.0, 50.0, 32.0, 24.0)
    assert type(c.width) is int and type(c.height) is int and c == Camera("pinhole", 64, 48, 50, 50, 32, 24)
    assert type(Camera("pinhole", 64, 48, 50, 50, 32, 24).fx) is float


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"model": "kannala"}, CameraModelError, "unknown camera model"),
        ({"model": "OpenCV"}, CameraModelError, "unknown camera model"),
        ({"fx": 0.0}, GeometryError, "focal lengths must be positive"),
        ({"fy": -300.0}, GeometryError, "focal lengths must be positive"),
        ({"fx": float("nan")}, GeometryError, "fx must be finite"),
        ({"cy": float("inf")}, GeometryError, "cy must be finite"),
        ({"width": 0}, GeometryError, "width and height must be positive"),
        ({"height": -4}, GeometryError, "width and height must be positive"),
        ({"width": 64.5}, GeometryError, "whole number"),
        ({"height": "48px"}, GeometryError, "whole number"),
        ({"width": float("nan")}, GeometryError, "whole number"),
        ({"fx": "fast"}, GeometryError, "fx must be a number"),
        ({"distortion": (0.1, 0.2, 0.0)}, CameraModelError, "distortion"),
        ({"distortion": (0.0,) * 8}, CameraModelError, "distortion"),
        ({"distortion": (0.1, float("nan"), 0.0, 0.0)}, GeometryError, "finite"),
        ({"model": "fisheye", "distortion": (0.1,) * 5}, CameraModelError, "distortion"),
        ({"model": "pinhole", "distortion": (0.1,) * 4}, CameraModelError, "distortion"),
    ],
)
def test_camera_refuses_bad_values(kwargs: dict, error: type[Exception], message: str) -> None:
    base = {"model": "opencv", "width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0,
            "distortion": (0.1, 0.0, 0.0, 0.0)}
    base.update(kwargs)
    with pytest.raises(error, match=message):
        Camera(**base)


def test_camera_pinhole_refuses_bad_matrix() -> None:
    with pytest.raises(GeometryError, match=r"\(3, 3\)"):
        Camera.pinhole(np.eye(4), 10, 10)


def _inverse_depth(depth: np.ndarray) -> np.ndarray:
    return np.where(depth > 0, 1.0 / np.where(depth > 0, depth, 1.0), 0.0)


def _bilinear_on_planes(inv: np.ndarray, us: np.ndarray, vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear sample of ``inv`` at (us, vs) and a mask where the four neighbours lie on one plane
    (inverse z-depth is affine in pixel coordinates on a plane, so bilinear sampling is then exact)."""
    u0 = np.floor(us).astype(int)
    v0 = np.floor(vs).astype(int)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < inv.shape[1]) & (v0 + 1 < inv.shape[0])
    u0 = np.clip(u0, 0, inv.shape[1] - 2)
    v0 = np.clip(v0, 0, inv.shape[0] - 2)
    a, b = inv[v0, u0], inv[v0, u0 + 1]
    c, d = inv[v0 + 1, u0], inv[v0 + 1, u0 + 1]
    fu, fv = us - u0, vs - v0
    val = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
    planar = inside & (np.abs(a + d - b - c) < 1e-6) & (np.minimum.reduce([a, b, c, d]) > 0)
    # Affine across the block in both directions (same gradient on both rows / columns).
    planar &= np.abs((b - a) - (d - c)) < 1e-6
    return val, planar


@pytest.mark.parametrize(("w2", "h2"), [(80, 60), (100, 75), (240, 180)])
def test_scale_intrinsics_matches_resized_rendering(w2: int, h2: int) -> None:
    scene = default_room(0)
    _, depth = scene.render(K, W, H, POSE)
    sx, sy = w2 / W, h2 / H
    K2 = scale_intrinsics(K, sx, sy)
    _, depth2 = scene.render(K2, w2, h2, POSE)
    # Geometry from the rescaled intrinsics lies on the scene (same world points as at full size).
    pts2 = transform_points(POSE, backproject_depth(depth2, K2)[depth2 > 0].astype(np.float64))
    assert np.abs(scene.distance_to_surface(pts2)).max() < 1e-5
    # Pixel centre (u2, v2) of the resized image sits at ((u2 + 0.5) / s - 0.5) in the full image:
    # on planar patches the inverse depth there is the bilinear sample of the full-size inverse depth.
    u2, v2 = pixel_grid(h2, w2, np.float64)
    us, vs = (u2 + 0.5) / sx - 0.5, (v2 + 0.5) / sy - 0.5
    inv = _inverse_depth(depth.astype(np.float64))
    ref, planar = _bilinear_on_planes(inv, us, vs)
    inv2 = _inverse_depth(depth2.astype(np.float64))
    assert planar.mean() > 0.9
    err = np.abs(inv2 - ref)[planar]
    assert np.quantile(err, 0.99) < 1e-6  # float32 depth rounding only (1/m)
    # The naive convention c' = c * s puts the samples half a pixel off: clearly worse.
    Kn = K.copy()
    Kn[0] *= sx
    Kn[1] *= sy
    _, depth_naive = scene.render(Kn, w2, h2, POSE)
    err_naive = np.abs(_inverse_depth(depth_naive.astype(np.float64)) - ref)[planar]
    assert np.median(err_naive) > 100 * np.median(err) + 1e-6
    # cv2.resize (bilinear, used on images and depth maps) follows the same pixel-centre convention.
    if (w2, h2) == (80, 60):
        resized = cv2.resize(inv, (w2, h2), interpolation=cv2.INTER_LINEAR)
        assert np.quantile(np.abs(resized - inv2)[planar], 0.99) < 1e-5


def test_scale_intrinsics_batched_and_identity() -> None:
    Ks = np.stack([K, 2 * K])
    Ks[1, 2, 2] = 1.0
    out = scale_intrinsics(Ks, 0.5, 0.25)
    assert out.shape == (2, 3, 3)
    np.testing.assert_allclose(out[0], scale_intrinsics(K, 0.5, 0.25))
    np.testing.assert_array_equal(scale_intrinsics(K, 1.0, 1.0), K)
    back = scale_intrinsics(scale_intrinsics(K, 0.3, 0.7), 1 / 0.3, 1 / 0.7)
    np.testing.assert_allclose(back, K, atol=1e-12)


def test_pinhole_projection_round_trip() -> None:
    scene = default_room(1)
    _, depth = scene.render(K, W, H, POSE)
    pts = backproject_depth(depth, K)
    assert pts.shape == (H, W, 3) and pts.dtype == np.float32
    uv, z = project_points(pts.reshape(-1, 3).astype(np.float64), K)
    u, v = pixel_grid(H, W, np.float64)
    ok = depth.ravel() > 0
    np.testing.assert_allclose(uv[ok], np.c_[u.ravel(), v.ravel()][ok], atol=1e-3)
    np.testing.assert_allclose(z, depth.ravel(), atol=1e-6)
    assert np.all(~np.isfinite(uv[~ok]))  # z = 0 -> non-finite pixels
    p = unproject_pixels(np.c_[u.ravel(), v.ravel()][ok], depth.ravel()[ok], K)
    np.testing.assert_allclose(p, pts.reshape(-1, 3)[ok], rtol=1e-5, atol=1e-5)
    # Batched backprojection with batched intrinsics equals per-frame backprojection.
    K2 = scale_intrinsics(K, 1.0, 1.0) * np.array([[1.1], [1.0], [1.0]])
    both = backproject_depth(np.stack([depth, depth]), np.stack([K, K2]))
    np.testing.assert_array_equal(both[1], backproject_depth(depth, K2))
    vals, inb = sample_nearest(depth, np.array([[0.4, 0.4], [W - 0.4, H - 0.6], [-0.6, 0.0], [np.nan, 1.0]]))
    np.testing.assert_array_equal(inb, [True, False, False, False])
    assert vals[0] == depth[0, 0]


# --- distortion models against OpenCV -------------------------------------------------------------

OPENCV_CAMS = [
    Camera("opencv", 640, 480, 500.0, 505.0, 320.0, 240.0, (-0.28, 0.07, 1e-3, -5e-4, 0.01)),
    Camera("opencv", 640, 480, 450.0, 450.0, 310.0, 250.0, (0.12, -0.05, -2e-3, 1e-3)),
    Camera("opencv", 320, 240, 260.0, 255.0, 160.0, 118.0, (-0.4, 0.0, 0.0, 0.0, 0.0)),  # folds at r² = 5/6
]
FISHEYE_CAMS = [
    Camera("fisheye", 640, 480, 250.0, 250.0, 320.0, 240.0, (0.05, -0.01, 0.003, -0.0005)),
    Camera("fisheye", 752, 480, 190.0, 191.0, 370.0, 245.0, (-0.01, 0.02, -0.01, 0.001)),
    Camera("fisheye", 640, 480, 200.0, 200.0, 320.0, 240.0, (0.0, 0.0, 0.0, 0.0)),
]
_CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)


def _cv2_undistort(src: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """cv2.undistortPoints with our iteration criteria: OpenCV 5 takes ``criteria=``; OpenCV 4 has it in
    ``undistortPointsIter`` (R = identity, P = None)."""
    if hasattr(cv2, "undistortPointsIter"):
        return cv2.undistortPointsIter(src, K, D, None, None, _CRIT)
    return cv2.undistortPoints(src, K, D, criteria=_CRIT)


def _points_in_front(n: int, seed: int, max_tan: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-max_tan, max_tan, size=(n, 2))
    return np.c_[xy, np.ones(n)] * rng.uniform(0.2, 8.0, size=(n, 1))


@pytest.mark.parametrize("cam", OPENCV_CAMS)
def test_opencv_model_matches_cv2(cam: Camera) -> None:
    p = _points_in_front(2000, 0, 0.8)
    uv, valid = project(cam, p)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-6)  # identical formula, ~1e-13 px in practice
    r2 = (p[:, 0] ** 2 + p[:, 1] ** 2) / p[:, 2] ** 2
    np.testing.assert_array_equal(valid, r2 < max_valid_radius2(cam))
    assert valid.mean() > 0.5
    rays, ok = unproject_valid(cam, uv[valid])
    assert ok.all()
    np.testing.assert_allclose(rays[:, 2], 1.0)
    np.testing.assert_allclose(rays, p[valid] / p[valid, 2:], atol=1e-10)  # exact inverse
    # OpenCV's fixed-point undistortion stalls near a fold of the radial polynomial (there our Newton
    # inverse is still exact, see above): compare where it converges, inside half the fold radius².
    sel = r2[valid] < 0.5 * max_valid_radius2(cam)
    und = _cv2_undistort(uv[valid][sel][:, None], cam.K, np.array(cam.distortion))[:, 0]
    np.testing.assert_allclose(rays[sel, :2] * [cam.fx, cam.fy], und * [cam.fx, cam.fy], atol=1e-6)
    # Behind the camera never projects.
    assert not project(cam, -p)[1].any()


def test_opencv_fold_is_reported_invalid() -> None:
    cam = OPENCV_CAMS[2]
    assert max_valid_radius2(cam) == pytest.approx(1.0 / 1.2)
    assert np.isinf(max_valid_radius2(OPENCV_CAMS[0]))
    # A pixel beyond the image of the fold radius has no inverse: flagged, not silently wrong.
    r_fold = np.sqrt(1.0 / 1.2)
    rd_max = r_fold * (1 - 0.4 * r_fold**2)
    uv = np.array([[cam.cx + cam.fx * rd_max * 1.05, cam.cy], [cam.cx + cam.fx * rd_max * 0.9, cam.cy]])
    _, ok = unproject_valid(cam, uv)
    np.testing.assert_array_equal(ok, [False, True])


@pytest.mark.parametrize("cam", FISHEYE_CAMS)
def test_fisheye_model_matches_cv2(cam: Camera) -> None:
    rng = np.random.default_rng(1)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * rng.uniform(0.2, 8.0, size=(3000, 1))
    uv, valid = project(cam, p)
    theta = np.arccos(d[:, 2])
    np.testing.assert_array_equal(valid, theta < max_valid_angle(cam))
    front = p[:, 2] > 0
    D = np.array(cam.distortion)
    ref, _ = cv2.fisheye.projectPoints(p[front][:, None], np.zeros(3), np.zeros(3), cam.K, D)
    np.testing.assert_allclose(uv[front], ref[:, 0], atol=1e-6)
    # Unprojection is the exact inverse on the whole valid domain, beyond 90° included.
    rays, ok = unproject_valid(cam, uv[valid])
    assert ok.all() and (theta[valid] > np.pi / 2).any()
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(rays, d[valid], atol=1e-10)
    # OpenCV's undistortPoints returns x/z, y/z: compare where that is well conditioned (θ < 80°).
    sel = valid & (theta < np.radians(80))
    und = cv2.fisheye.undistortPoints(uv[sel][:, None], cam.K, D, criteria=_CRIT)[:, 0]
    r_sel, _ = unproject_valid(cam, uv[sel])
    np.testing.assert_allclose(r_sel[:, :2] / r_sel[:, 2:] * cam.fx, und * cam.fx, atol=1e-6)


def test_pinhole_model_and_pixel_round_trip() -> None:
    cam = Camera.pinhole(K, W, H)
    p = _points_in_front(500, 3, 0.6)
    uv, valid = project(cam, p)
    ref, _ = project_points(p, K)
    assert valid.all()
    np.testing.assert_allclose(uv, ref, atol=1e-12)
    np.testing.assert_allclose(unproject(cam, uv), p / p[:, 2:], atol=1e-12)
    # Pixel -> ray -> pixel is the identity for every model over its whole image.
    for c in [cam, *OPENCV_CAMS[:2], *FISHEYE_CAMS]:
        u, v = pixel_grid(c.height, c.width, np.float64)
        grid = np.c_[u.ravel(), v.ravel()][::7]
        rays, ok = unproject_valid(c, grid)
        uv2, ok2 = project(c, rays[ok])
        assert ok.all() and ok2.all(), c
        np.testing.assert_allclose(uv2, grid, atol=1e-6)


def test_projection_refuses_bad_shapes() -> None:
    cam = FISHEYE_CAMS[0]
    with pytest.raises(GeometryError):
        project(cam, np.zeros((4, 2)))
    with pytest.raises(GeometryError):
        unproject(cam, np.zeros((4, 3)))
