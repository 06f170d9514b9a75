"""Pinhole projection and back-projection (OpenCV axes: x right, y down, z forward; metres; pixels)."""

from __future__ import annotations

import numpy as np


def pixel_grid(height: int, width: int, dtype: type = np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``(u, v)``, each ``(H, W)``, with the OpenCV convention (centre of the
    top-left pixel at (0, 0))."""
    v, u = np.mgrid[0:height, 0:width].astype(dtype)
    return u, v


def backproject_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth maps ``(..., H, W)`` (z-depth, metres) and intrinsics ``(..., 3, 3)`` -> camera-frame
    points ``(..., H, W, 3)`` float32. Invalid depth (0) gives the origin."""
    depth = np.asarray(depth, dtype=np.float32)
    K = np.asarray(K, dtype=np.float32)
    H, W = depth.shape[-2:]
    u, v = pixel_grid(H, W)
    fx = K[..., 0, 0, None, None]
    fy = K[..., 1, 1, None, None]
    cx = K[..., 0, 2, None, None]
    cy = K[..., 1, 2, None, None]
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    return np.stack([x, y, depth], axis=-1)


def unproject_pixels(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` with z-depths ``(N,)`` through intrinsics ``(3, 3)`` -> camera points ``(N, 3)``."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def project_points(p_cam: np.ndarray, K: np.ndarray, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``(..., 3)`` through intrinsics ``(3, 3)`` -> (pixels ``(..., 2)``, z ``(...,)``).

    Points with ``z <= eps`` get non-finite pixels; callers mask with ``z > 0``.
    """
    p = np.asarray(p_cam)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zi = np.where(z > eps, 1.0 / np.where(z > eps, z, 1.0), np.nan)
    u = K[0, 0] * p[..., 0] * zi + K[0, 2]
    v = K[1, 1] * p[..., 1] * zi + K[1, 2]
    return np.stack([u, v], axis=-1), z


def sample_nearest(image: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-pixel lookup of ``image`` ``(H, W, ...)`` at ``uv`` ``(N, 2)`` -> (values ``(N, ...)``,
    in-bounds mask ``(N,)``). Out-of-bounds entries return the value at (0, 0) and False."""
    H, W = image.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    finite = np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1])
    uv = np.where(finite[:, None], np.clip(uv, -1.0, max(H, W) + 1.0), -1.0)  # no NaN/huge -> int cast
    ui = np.rint(uv[:, 0]).astype(np.int64)
    vi = np.rint(uv[:, 1]).astype(np.int64)
    ok = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H) & finite
    ui = np.where(ok, ui, 0)
    vi = np.where(ok, vi, 0)
    return image[vi, ui], ok
