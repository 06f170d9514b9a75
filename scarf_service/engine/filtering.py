"""Confidence and range filtering of predicted depth, and back-projection of the kept pixels (method step 4).

Shapes: a submap is ``N`` frames of ``(h, w)`` pixels. Depth is z-depth in metres (camera frame, OpenCV
axes); confidence is unitless, higher is better, 0 = no prediction.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from scarf_service.errors import InvalidInputError
from scarf_service.geometry.projection import pixel_grid
from scarf_service.geometry.se3 import validate_pose

DEFAULT_CONFIDENCE_PERCENTILE = 25.0


def _check_stack(name: str, a: np.ndarray) -> None:
    if a.ndim != 3:
        raise InvalidInputError(f"{name} must have shape (N, h, w), got {a.shape}")


def confidence_threshold(confidence: np.ndarray, percentile: float) -> float:
    """The ``percentile`` (0-100) of the positive, finite values of ``confidence`` ``(N, h, w)``.

    Pooled over the whole submap. ``percentile <= 0`` returns 0.0 (keep every positive confidence), and
    so does a percentile that reaches the largest value (constant, uninformative confidence); no
    positive finite value at all returns ``inf`` (nothing passes ``confidence > threshold``).
    """
    c = np.asarray(confidence)
    _check_stack("confidence", c)
    if not 0.0 <= float(percentile) < 100.0:
        raise InvalidInputError(f"percentile must be in [0, 100), got {percentile}")
    if percentile <= 0.0:
        return 0.0
    with np.errstate(invalid="ignore"):
        vals = c[(c > 0) & (c < np.inf)]  # positive and finite (NaN fails both comparisons)
    if vals.size == 0:
        return float("inf")
    # np.percentile's default (linear) rule, via one partition instead of its slower general path
    pos = float(percentile) / 100.0 * (vals.size - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, vals.size - 1)
    part = np.partition(vals, lo)  # one selection (a list of kth is several times slower)
    vlo = float(part[lo])
    vhi = float(part[lo + 1:].min()) if hi != lo else vlo
    thr = vlo + (pos - lo) * (vhi - vlo)
    if thr >= float(vals.max()):
        # uninformative confidence (e.g. uploaded depth without confidence: all 1): nothing to rank by,
        # so the percentile filter keeps every positive value instead of dropping them all
        return 0.0
    return thr


def filter_depth(depth: np.ndarray, confidence: np.ndarray, *,
                 percentile: float = DEFAULT_CONFIDENCE_PERCENTILE, d_max: float | None = None,
                 sky: np.ndarray | None = None) -> np.ndarray:
    """Pixels to keep ``(N, h, w)`` bool.

    Drops: confidence at or below the submap's ``percentile`` threshold (see ``confidence_threshold``),
    depth <= 0, depth > ``d_max`` (metres, when given), ``sky`` (``(N, h, w)`` bool, True = sky), and
    non-finite depth or confidence.
    """
    depth = np.asarray(depth)
    confidence = np.asarray(confidence)
    _check_stack("depth", depth)
    if confidence.shape != depth.shape:
        raise InvalidInputError(
            f"confidence shape {confidence.shape} does not match depth shape {depth.shape}")
    if d_max is not None and not (np.isfinite(d_max) and d_max > 0):
        raise InvalidInputError(f"d_max must be a positive finite distance in metres, got {d_max}")
    thr = confidence_threshold(confidence, percentile)
    with np.errstate(invalid="ignore"):
        valid = (depth > 0) & np.isfinite(depth) & np.isfinite(confidence) & (confidence > thr)
        if d_max is not None:
            valid &= depth <= d_max
    if sky is not None:
        sky = np.asarray(sky)
        if sky.shape != depth.shape:
            raise InvalidInputError(f"sky mask shape {sky.shape} does not match depth shape {depth.shape}")
        valid &= ~sky.astype(bool, copy=False)
    return valid


def backproject_valid(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """World points of the kept pixels.

    depth ``(N, h, w)`` metres, valid ``(N, h, w)`` bool, K ``(N, 3, 3)``, T_world_cam ``(N, 4, 4)``
    -> (points ``(P, 3)`` float32 world frame, flat index ``(P,)`` int64 into ``(N, h, w)``, frame-major).
    """
    depth = np.asarray(depth)
    valid = np.asarray(valid, dtype=bool)
    _check_stack("depth", depth)
    n, h, w = depth.shape
    if valid.shape != depth.shape:
        raise InvalidInputError(f"valid shape {valid.shape} does not match depth shape {depth.shape}")
    K = np.asarray(K, np.float64)
    if K.shape != (n, 3, 3):
        raise InvalidInputError(f"K must have shape {(n, 3, 3)}, got {K.shape}")
    T = validate_pose(T_world_cam)
    if T.shape != (n, 4, 4):
        raise InvalidInputError(f"T_world_cam must have shape {(n, 4, 4)}, got {T.shape}")
    flat = np.flatnonzero(valid)
    z = depth.reshape(-1)[flat].astype(np.float32, copy=False)
    u_grid, v_grid = _flat_pixel_grid(h, w)
    M = np.zeros((n, 3, 4))  # [R K^-1 | t]: homogeneous pixel times depth -> world
    M[:, :, :3] = T[:, :3, :3] @ np.linalg.inv(K)
    M[:, :, 3] = T[:, :3, 3]
    M = M.astype(np.float32)
    out = np.empty((len(flat), 3), np.float32)
    bounds = np.searchsorted(flat, np.arange(n + 1) * (h * w))
    for f in range(n):  # a handful of frames; vectorized over pixels
        lo, hi = bounds[f], bounds[f + 1]
        local = flat[lo:hi] - f * h * w
        u, v, zf = u_grid[local], v_grid[local], z[lo:hi]
        for k in range(3):  # each world coordinate in a contiguous buffer, then one strided write
            c = u * M[f, k, 0]
            c += v * M[f, k, 1]
            c += M[f, k, 2]
            c *= zf
            c += M[f, k, 3]
            out[lo:hi, k] = c
    return out, flat


@lru_cache(maxsize=8)
def _flat_pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Flattened pixel-centre coordinates (u, v), each ``(h * w,)`` float32, read-only (cached)."""
    u, v = (g.reshape(-1) for g in pixel_grid(h, w))
    u.flags.writeable = False
    v.flags.writeable = False
    return u, v
