"""Rectification of distorted camera images to pinhole images (done before depth inference).

The rectified camera shares the source camera's centre and orientation: the pose ``T_world_cam`` is
unchanged, and depth stays the camera-frame z of the same 3-D points. Images are resampled bilinearly;
depth and confidence with nearest neighbour (never blended across depth edges). Remap maps are built
once per (camera, fov, size) and kept in a bounded, thread-safe LRU cache.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.camera import Camera, scale_intrinsics
from scarf_service.geometry.distortion import max_valid_angle, project
from scarf_service.geometry.projection import pixel_grid

#: Horizontal field of view (degrees) of the virtual pinhole made from a fisheye camera by default.
DEFAULT_FISHEYE_HFOV_DEG = 90.0
#: Remap maps kept per ``Rectifier`` (one entry per camera / fov / size).
DEFAULT_CACHE_SIZE = 16
#: Map value for target pixels with no source pixel: far outside, so ``cv2.remap`` gives the border 0.
_OUTSIDE = -1000.0


def _virtual_pinhole(width: int, height: int, fov_deg: float) -> Camera:
    """A pinhole camera ``width`` x ``height`` with horizontal field of view ``fov_deg``, square
    pixels and the principal point at the image centre."""
    if not (math.isfinite(fov_deg) and 0.0 < fov_deg < 180.0):
        raise GeometryError(f"rectified field of view must be in (0, 180) degrees, got {fov_deg}")
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return Camera("pinhole", width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def rectified_camera(
    camera: Camera, fov_deg: float | None = None, size: tuple[int, int] | None = None
) -> Camera:
    """The pinhole camera that ``camera``'s images are rectified to. ``size`` is (width, height).

    - ``pinhole`` (or ``opencv`` with zero coefficients), no ``fov_deg``/``size``: the same intrinsics.
    - ``opencv``: same size and the same fx, fy, cx, cy (the undistorted image of the same lens).
    - ``fisheye``: a virtual pinhole with horizontal field of view ``fov_deg`` (default
      ``DEFAULT_FISHEYE_HFOV_DEG``), square pixels, centred principal point, at the source size.
    With ``fov_deg`` any model gets that virtual pinhole; with ``size`` only, the default rectified
    intrinsics are rescaled to ``size`` (pixel-centre convention of ``scale_intrinsics``).
    """
    if size is not None:
        w, h = int(size[0]), int(size[1])
        if w <= 0 or h <= 0:
            raise GeometryError(f"rectified size must be positive (width, height), got {size}")
    else:
        w, h = camera.width, camera.height
    if camera.model == "fisheye" and fov_deg is None:
        fov_deg = DEFAULT_FISHEYE_HFOV_DEG
    if fov_deg is not None:
        out = _virtual_pinhole(w, h, float(fov_deg))
        if camera.model == "fisheye":
            half_diag = math.atan(math.hypot((w - 1) / 2.0, (h - 1) / 2.0) / out.fx)
            if half_diag >= max_valid_angle(camera):
                raise GeometryError(
                    f"rectified view ({fov_deg} deg horizontal, {w}x{h}) reaches beyond the fisheye "
                    f"model's valid angle ({math.degrees(max_valid_angle(camera)):.1f} deg off-axis)"
                )
        return out
    if camera.model == "pinhole" and size is None:
        return camera
    base = Camera.pinhole(camera.K, camera.width, camera.height)
    if size is None:
        return base
    K = scale_intrinsics(base.K, w / camera.width, h / camera.height)
    return Camera.pinhole(K, w, h)


@dataclass(frozen=True)
class RectifyMaps:
    """Remap tables from a target pinhole camera into a source camera.

    linear: (map1 (H, W, 2) int16, map2 (H, W) uint16) fixed-point maps for bilinear ``cv2.remap``.
    nearest: (H, W, 2) int16 source pixel per target pixel (rounded) for nearest-neighbour lookup.
    valid: (H, W) bool, target pixels whose source position lies inside the source image.
    source_uv: (H, W, 2) float32 exact source pixel coordinates (-1000 where invalid).
    """

    target: Camera
    linear: tuple[np.ndarray, np.ndarray]
    nearest: np.ndarray
    valid: np.ndarray
    source_uv: np.ndarray


@dataclass
class RectifiedImage:
    """A rectified frame. image (H, W, 3) uint8; K (3, 3) float64 pinhole intrinsics of ``image``;
    camera the pinhole ``Camera``; depth (H, W) float32 camera-frame z (metres, 0 = invalid) or None;
    confidence (H, W) float32 or None; valid (H, W) bool where the source camera saw the pixel."""

    image: np.ndarray
    K: np.ndarray
    camera: Camera
    depth: np.ndarray | None
    confidence: np.ndarray | None
    valid: np.ndarray


def build_maps(source: Camera, target: Camera) -> RectifyMaps:
    """Remap tables that sample ``source`` images at the rays of the pinhole ``target`` camera
    (same camera centre and orientation)."""
    if target.model != "pinhole":
        raise GeometryError(f"rectification target must be a pinhole camera, got {target.model!r}")
    u, v = pixel_grid(target.height, target.width, np.float64)
    rays = np.stack([(u - target.cx) / target.fx, (v - target.cy) / target.fy, np.ones_like(u)], -1)
    uv, ok = project(source, rays.reshape(-1, 3))
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= source.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= source.height - 1)
    uv = np.where(ok[:, None], uv, _OUTSIDE).astype(np.float32).reshape(target.height, target.width, 2)
    # (OpenCV's stubs type map2 as a required array; None is its documented "no second map")
    linear = cv2.convertMaps(uv, None, cv2.CV_16SC2, nninterpolation=False)  # type: ignore[call-overload]
    nearest, _ = cv2.convertMaps(uv, None, cv2.CV_16SC2, nninterpolation=True)  # type: ignore[call-overload]
    return RectifyMaps(target, (linear[0], linear[1]), nearest, ok.reshape(target.height, target.width), uv)


class Rectifier:
    """Rectifies images of any ``Camera`` model to pinhole images; caches remap maps (thread-safe LRU)."""

    def __init__(self, cache_size: int = DEFAULT_CACHE_SIZE) -> None:
        if cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self._cache: OrderedDict[tuple, RectifyMaps] = OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()
        self.builds = 0  #: number of map builds so far (cache misses)

    def maps(self, camera: Camera, fov_deg: float | None = None, size: tuple[int, int] | None = None
             ) -> RectifyMaps:
        """The (cached) remap tables from ``rectified_camera(camera, fov_deg, size)`` into ``camera``."""
        key = (camera, None if fov_deg is None else float(fov_deg),
               None if size is None else (int(size[0]), int(size[1])))
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        maps = build_maps(camera, rectified_camera(camera, fov_deg, size))  # outside the lock
        with self._lock:
            self.builds += 1
            self._cache[key] = maps
            self._cache.move_to_end(key)
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return maps

    def rectify(
        self,
        camera: Camera,
        image: np.ndarray,
        depth: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
        *,
        fov_deg: float | None = None,
        size: tuple[int, int] | None = None,
    ) -> RectifiedImage:
        """Rectify ``image`` (H, W, 3) uint8 (and optional ``depth`` (H, W) float32 z in metres,
        ``confidence`` (H, W)) of ``camera`` to its pinhole ``rectified_camera``.

        A camera that is already pinhole (no ``fov_deg``/``size``) returns its arrays untouched."""
        H, W = camera.height, camera.width
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[:2] != (H, W):
            raise InvalidInputError(f"image must be ({H}, {W}, C) for this camera, got {image.shape}")
        for name, arr in (("depth", depth), ("confidence", confidence)):
            if arr is not None and np.shape(arr) != (H, W):
                raise InvalidInputError(f"{name} must be ({H}, {W}) for this camera, got {np.shape(arr)}")
        target = rectified_camera(camera, fov_deg, size)
        same = target.K.tolist() == camera.K.tolist() and (target.width, target.height) == (W, H)
        if camera.is_pinhole and same:
            return RectifiedImage(image, target.K, target, depth, confidence, np.ones((H, W), bool))
        m = self.maps(camera, fov_deg, size)
        img = cv2.remap(np.ascontiguousarray(image), m.linear[0], m.linear[1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if img.ndim == 2:
            img = img[..., None]
        out_d = None if depth is None else self._nearest(np.asarray(depth, np.float32), m)
        out_c = None if confidence is None else self._nearest(np.asarray(confidence, np.float32), m)
        return RectifiedImage(img, target.K, target, out_d, out_c, m.valid)

    @staticmethod
    def _nearest(arr: np.ndarray, m: RectifyMaps) -> np.ndarray:
        """Nearest-neighbour lookup of a (H, W) map; 0 outside the source image."""
        # (OpenCV's stubs type map2 as a required array; None: ``m.nearest`` holds both coordinates)
        return cv2.remap(np.ascontiguousarray(arr), m.nearest, None, cv2.INTER_NEAREST,  # type: ignore[call-overload]
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
