"""Which frame pairs of a submap to match: each frame against up to ``max_previous`` earlier frames whose
view frusta can overlap.

Frustum test (vectorized over all candidate pairs and samples at once): frame i's frustum is sampled on a
``grid`` x ``grid`` pixel lattice (corners and borders included) at ``n_depths`` log-spaced depths in its
depth range; the samples go to world and into frame j; the pair is kept when more than ``min_overlap``
of them land inside j's image in front of j (z > 0). This is a necessary condition for co-visibility,
not a sufficient one (occlusion is ignored), which is what a pair pre-filter should be.
"""

from __future__ import annotations

import numpy as np

from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import invert_pose, validate_pose

#: orthonormality tolerance on input poses (datasets such as 7-Scenes store rotations good to ~1e-4)
POSE_TOL = 1e-3
#: a median depth d becomes the depth range [d / MEDIAN_RANGE_FACTOR, d * MEDIAN_RANGE_FACTOR]
MEDIAN_RANGE_FACTOR = 2.0


def frustum_samples(
    K: np.ndarray, size: tuple[int, int], depth_range: np.ndarray, grid: int = 8, n_depths: int = 4
) -> np.ndarray:
    """Camera-frame points (N, S, 3) sampling each frustum: K (N, 3, 3), size (h, w) pixels, depth_range
    (N, 2) z-depths (near, far) metres; S = grid * grid * n_depths."""
    h, w = size
    us = np.linspace(0.0, w - 1.0, grid)
    vs = np.linspace(0.0, h - 1.0, grid)
    u, v = (a.ravel() for a in np.meshgrid(us, vs))
    near = depth_range[:, 0:1]
    far = depth_range[:, 1:2]
    f = np.linspace(0.0, 1.0, n_depths)[None, :]
    z = near * (far / near) ** f  # (N, D) log-spaced
    x = (u[None, :] - K[:, 0, 2:3]) / K[:, 0, 0:1]  # (N, G)
    y = (v[None, :] - K[:, 1, 2:3]) / K[:, 1, 1:2]
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)  # (N, G, 3)
    pts = rays[:, None, :, :] * z[:, :, None, None]  # (N, D, G, 3)
    return pts.reshape(len(K), -1, 3)


def _depth_range(depth_range: np.ndarray, n: int) -> np.ndarray:
    d = np.asarray(depth_range, np.float64)
    if d.shape == (n,):
        d = np.stack([d / MEDIAN_RANGE_FACTOR, d * MEDIAN_RANGE_FACTOR], axis=1)
    if d.shape != (n, 2):
        raise InvalidInputError(
            f"depth_range must be ({n}, 2) (near, far) or ({n},) median depths, got {d.shape}"
        )
    if not np.all(np.isfinite(d)) or np.any(d[:, 0] <= 0) or np.any(d[:, 1] < d[:, 0]):
        raise InvalidInputError("depth_range must be finite with 0 < near <= far")
    return d


def overlap_fraction(
    K: np.ndarray,
    T_world_cam: np.ndarray,
    size: tuple[int, int],
    depth_range: np.ndarray,
    pairs: np.ndarray,
    grid: int = 8,
    n_depths: int = 4,
) -> np.ndarray:
    """Share (P,) of frame i's frustum samples that land inside frame j's image in front of j, for pairs
    (P, 2) of (i, j) indices. Shapes as in :func:`select_pairs`."""
    h, w = size
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return np.zeros(0)
    samples = frustum_samples(K, size, depth_range, grid, n_depths)  # (N, S, 3) camera i
    i, j = pairs[:, 0], pairs[:, 1]
    T_j_i = invert_pose(T_world_cam[j]) @ T_world_cam[i]  # (P, 4, 4)
    p = np.einsum("pab,psb->psa", T_j_i[:, :3, :3], samples[i]) + T_j_i[:, None, :3, 3]
    z = p[..., 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    Kj = K[j]
    u = Kj[:, 0, 0, None] * p[..., 0] / zs + Kj[:, 0, 2, None]
    v = Kj[:, 1, 1, None] * p[..., 1] / zs + Kj[:, 1, 2, None]
    inside = front & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    return inside.mean(axis=1)


def select_pairs(
    K: np.ndarray,
    T_world_cam: np.ndarray,
    size: tuple[int, int],
    depth_range: np.ndarray,
    max_previous: int = 5,
    *,
    min_overlap: float = 0.0,
    grid: int = 8,
    n_depths: int = 4,
) -> list[tuple[int, int]]:
    """Frame pairs ``(i, j)``, ``j < i``, to match inside one submap.

    K (N, 3, 3) or (3, 3) shared; T_world_cam (N, 4, 4); size (h, w) pixels of the images K refers to;
    depth_range (N, 2) (near, far) z-depth metres, or (N,) median depths (range [d/2, 2d]).
    Each frame i is paired with the frames i-1 ... i-max_previous whose frustum overlap share
    (see :func:`overlap_fraction`) exceeds ``min_overlap`` (default: at least one sample).
    Ordered by i, then by j descending (nearest previous first).
    """
    T = validate_pose(T_world_cam, "T_world_cam", POSE_TOL)
    if T.ndim != 3:
        raise InvalidInputError(f"T_world_cam must be (N, 4, 4), got {T.shape}")
    n = len(T)
    K = np.asarray(K, np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (n, 3, 3))
    if K.shape != (n, 3, 3) or not np.all(np.isfinite(K)):
        raise InvalidInputError(f"K must be (3, 3) or ({n}, 3, 3) finite, got {K.shape}")
    if len(size) != 2 or size[0] < 1 or size[1] < 1:
        raise InvalidInputError(f"size must be (h, w) positive, got {size}")
    if max_previous < 0:
        raise InvalidInputError(f"max_previous must be >= 0, got {max_previous}")
    d = _depth_range(depth_range, n)
    cand = [(i, j) for i in range(n) for j in range(i - 1, max(i - max_previous, 0) - 1, -1)]
    if not cand:
        return []
    frac = overlap_fraction(K, T, (int(size[0]), int(size[1])), d, np.array(cand), grid, n_depths)
    return [c for c, f in zip(cand, frac, strict=True) if f > min_overlap]
