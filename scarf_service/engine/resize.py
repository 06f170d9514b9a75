"""Resizing images, depth maps, confidences and intrinsics to the processing resolution.

Sizes are ``(width, height)`` tuples (OpenCV order); arrays are ``(H, W[, 3])`` or batched
``(N, H, W)``. Pixel centres follow OpenCV (the centre of the top-left pixel is (0, 0)), so a pixel
``u`` of the source maps to ``(u + 0.5) * s - 0.5`` in the target, consistently with
``geometry.camera.scale_intrinsics``.
"""

from __future__ import annotations

import cv2
import numpy as np

from scarf_service.errors import InvalidInputError
from scarf_service.geometry.camera import scale_intrinsics

Size = tuple[int, int]


def processing_size(
    width: int, height: int, long_side: int, multiple: int = 14, *, allow_upsample: bool = False
) -> Size:
    """Processing size ``(w, h)`` of a ``width`` x ``height`` image.

    The longer side is scaled to ``long_side`` and each side is then rounded to the nearest multiple
    of ``multiple`` (at least one ``multiple``), which keeps the aspect ratio as well as the rounding
    allows. Without ``allow_upsample`` an image smaller than ``long_side`` is not enlarged: its long
    side stays the input's and no side exceeds the input (sides are rounded *down* to the multiple
    where rounding to nearest would exceed the input).
    """
    width, height, long_side, multiple = int(width), int(height), int(long_side), int(multiple)
    if width <= 0 or height <= 0:
        raise InvalidInputError(f"image size must be positive, got {width}x{height}")
    if long_side <= 0 or multiple <= 0:
        raise InvalidInputError(f"long_side and multiple must be positive, got {long_side}, {multiple}")
    scale = long_side / max(width, height)
    if not allow_upsample:
        scale = min(scale, 1.0)
    out = []
    for side in (width, height):
        n = max(1, round(side * scale / multiple))
        if not allow_upsample and n * multiple > side:
            n = max(1, side // multiple)
        out.append(n * multiple)
    return out[0], out[1]


def _check_size(size: Size) -> tuple[int, int]:
    w, h = int(size[0]), int(size[1])
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"target size must be positive (w, h), got {size}")
    return w, h


def resize_image(image: np.ndarray, size: Size) -> np.ndarray:
    """Resize an RGB image ``(H, W, 3)`` uint8 to ``size = (w, h)`` -> ``(h, w, 3)`` uint8.

    Area averaging when both axes shrink (no aliasing), bilinear otherwise.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidInputError(f"image must be (H, W, 3), got shape {image.shape}")
    w, h = _check_size(size)
    H, W = image.shape[:2]
    if (w, h) == (W, H):
        return np.ascontiguousarray(image)
    interp = cv2.INTER_AREA if (w <= W and h <= H) else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(image), (w, h), interpolation=interp)


def nearest_indices(src: int, dst: int) -> np.ndarray:
    """Source index ``(dst,)`` int64 of each target sample for nearest resampling along one axis
    (pixel-centre convention)."""
    idx = np.floor((np.arange(dst) + 0.5) * (src / dst)).astype(np.int64)
    return np.clip(idx, 0, src - 1)


def _resize_nearest(arr: np.ndarray, size: Size, name: str) -> np.ndarray:
    if arr.ndim not in (2, 3):
        raise InvalidInputError(f"{name} must be (H, W) or (N, H, W), got shape {arr.shape}")
    w, h = _check_size(size)
    H, W = arr.shape[-2:]
    rows = nearest_indices(H, h)
    cols = nearest_indices(W, w)
    return arr[..., rows[:, None], cols[None, :]]


def _sanitize(arr: np.ndarray) -> np.ndarray:
    out = np.asarray(arr, dtype=np.float32)
    bad = ~np.isfinite(out) | (out <= 0)
    if bad.any():
        out = np.where(bad, np.float32(0.0), out)
    return out


def resize_depth(depth: np.ndarray, size: Size) -> np.ndarray:
    """Resize z-depth ``(H, W)`` or ``(N, H, W)`` to ``size = (w, h)`` -> ``(..., h, w)`` float32.

    Nearest sampling at pixel centres: depth values are never blended, so no valid depth is ever
    mixed with an invalid one (0) and no "flying pixels" appear at depth edges. Non-finite or
    non-positive inputs become 0 (invalid).
    """
    return _resize_nearest(_sanitize(depth), size, "depth")


def resize_confidence(confidence: np.ndarray, size: Size) -> np.ndarray:
    """Resize a confidence map ``(H, W)`` or ``(N, H, W)`` like ``resize_depth`` (nearest, so it stays
    aligned with the depth it describes). Non-finite or negative values become 0."""
    return _resize_nearest(_sanitize(confidence), size, "confidence")


def resize_intrinsics(K: np.ndarray, from_size: Size, to_size: Size) -> np.ndarray:
    """Intrinsics ``(..., 3, 3)`` float64 of an image resized from ``from_size = (W, H)`` to
    ``to_size = (w, h)`` (per-axis scale, pixel-centre convention)."""
    W, H = _check_size(from_size)
    w, h = _check_size(to_size)
    K = np.asarray(K, dtype=np.float64)
    if K.shape[-2:] != (3, 3):
        raise InvalidInputError(f"K must be (..., 3, 3), got shape {K.shape}")
    return scale_intrinsics(K, w / W, h / H)
