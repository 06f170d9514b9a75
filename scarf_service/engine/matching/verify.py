"""Pose-aware verification of matches between two frames whose poses are known (fixed SLAM poses).

Two checks, both vectorized over matches:

1. **Epipolar** (always): Sampson distance (pixels) of (u_a, u_b) to the fundamental matrix
   ``F = K_b^-T [t]x R K_a^-1`` of the relative pose ``T_b_a`` (Hartley & Zisserman, eq. 11.9).
   With (almost) zero baseline (``|t| < min_baseline`` metres) the epipolar geometry is undefined;
   then the **infinite homography** ``H = K_b R K_a^-1`` (pure rotation) transfers u_a into b and the
   pixel distance to u_b must be below the same ``epipolar_px`` threshold.
2. **Two-way reprojection through depth** (when depth maps are given): u_a is back-projected with
   its depth, moved into b and projected; likewise b -> a. The depth maps are assumed correct only up
   to a per-frame scale (±10%, fixed later by the frame-scale optimization) and relative noise, so a
   single depth is not transferred: the depth *interval* ``[z (1 - depth_rel_tol), z (1 + depth_rel_tol)]``
   is, which projects to a segment of the epipolar line in the other image. The match passes when
   u_b lies within ``reprojection_px`` of that segment (and the segment is in front of camera b).
   So the tolerance along the epipolar line grows with parallax exactly as the depth uncertainty
   does, while across it stays ``reprojection_px``. The default ``depth_rel_tol = 0.25`` covers a
   10% scale error on each frame plus ~10% relative noise.

Invalid depth (0, non-finite, or u outside the depth map) at a match pixel: that direction of the
reprojection check is skipped for that match (it keeps the epipolar verdict), unless
``require_depth=True``, which drops it. Reason: depth holes (sky, Kinect dropouts, range filter) are
not evidence against a match, and the frame-scale optimization skips such matches anyway.

Measured (504x378, SIFT, ``matching_bench``): on the analytic room 99.5% of the matches pass; on six
7-Scenes frames 0.6 s apart with their KinectFusion poses, 53%: pairs within ~5 degrees keep 90-98%,
pairs rotated by 7-14 degrees keep almost nothing, because those reference poses disagree with the
images by 1-2.5 degrees of relative rotation (RANSAC on the same matches: 75% inliers). That is the
check doing its job; with poses of lower quality raise ``epipolar_px``.

Depth maps must be on the pixel grid of ``K_a``/``K_b`` and the match coordinates (nearest-pixel lookup).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scarf_service.engine.matching.base import Matches
from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.projection import sample_nearest
from scarf_service.geometry.se3 import relative_pose, validate_pose

#: closest z (metres) in front of a camera a transferred depth segment may reach
MIN_FRONT_Z = 1e-3

#: orthonormality tolerance on input poses (datasets such as 7-Scenes store rotations good to ~1e-4)
POSE_TOL = 1e-3


@dataclass
class VerificationStats:
    """Survivor counts after each stage: ``n_in`` -> epipolar -> reprojection (= ``n_out``).

    ``n_reprojection`` equals ``n_epipolar`` when no depth is given. ``mode``: ``"epipolar"`` or
    ``"rotation"`` (zero baseline). ``n_depth_skipped``: epipolar survivors for which at least one
    direction of the reprojection check had no valid depth.
    """

    n_in: int
    n_epipolar: int
    n_reprojection: int
    n_out: int
    mode: str = "epipolar"
    n_depth_skipped: int = 0


def _check_K(K: np.ndarray, name: str) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise GeometryError(f"{name} must be a finite (3, 3) intrinsic matrix with positive focal lengths")
    return K


def skew(t: np.ndarray) -> np.ndarray:
    """Cross-product matrix (3, 3) of a 3-vector: ``skew(t) @ x == cross(t, x)``."""
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def fundamental_from_poses(K_a: np.ndarray, K_b: np.ndarray, T_b_a: np.ndarray) -> np.ndarray:
    """Fundamental matrix (3, 3) with ``x_b^T F x_a = 0`` for homogeneous pixels, from the pose ``T_b_a``
    (maps frame-a points to frame b). The translation is normalised to unit length (F is up to scale)."""
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    n = np.linalg.norm(t)
    if n <= 0:
        raise GeometryError("fundamental matrix undefined for zero baseline")
    E = skew(t / n) @ R
    return np.linalg.inv(K_b).T @ E @ np.linalg.inv(K_a)


def sampson_distance(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Sampson distance (N,) in pixels of matches uv_a, uv_b (N, 2) to the fundamental matrix F (3, 3)."""
    xa = np.concatenate([uv_a, np.ones((len(uv_a), 1))], axis=1)
    xb = np.concatenate([uv_b, np.ones((len(uv_b), 1))], axis=1)
    Fxa = xa @ F.T  # (N, 3): epipolar lines in b
    Ftxb = xb @ F  # (N, 3): epipolar lines in a
    num = np.einsum("ij,ij->i", xb, Fxa)
    den = Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2 + Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def rotation_transfer_distance(
    K_a: np.ndarray, K_b: np.ndarray, R_b_a: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray
) -> np.ndarray:
    """Pixel distance (N,) between u_b and u_a transferred by the infinite homography K_b R K_a^-1.
    Points that land behind camera b get ``inf``."""
    H = K_b @ R_b_a @ np.linalg.inv(K_a)
    x = np.concatenate([uv_a, np.ones((len(uv_a), 1))], axis=1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = x[:, :2] / x[:, 2:3]
        d = np.linalg.norm(uv - uv_b, axis=1)
    return np.where(x[:, 2] > 0, d, np.inf)


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (N,) from 2-D points p to segments [a, b], all (N, 2)."""
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(L2, 1e-300), 0.0, 1.0)
    return np.linalg.norm(a + s[:, None] * ab - p, axis=1)


def depth_interval_transfer_distance(
    uv_src: np.ndarray,
    z_src: np.ndarray,
    uv_dst: np.ndarray,
    K_src: np.ndarray,
    K_dst: np.ndarray,
    T_dst_src: np.ndarray,
    rel_tol: float,
) -> np.ndarray:
    """Pixel distance (N,) from ``uv_dst`` to the image in the destination camera of the source ray segment
    ``z in [z_src (1 - rel_tol), z_src (1 + rel_tol)]`` (z-depth of the source camera, metres).

    The segment is clipped to ``z_dst >= MIN_FRONT_Z``; a segment entirely behind the destination camera
    gives ``inf``. uv_* (N, 2) pixels, z_src (N,) metres, T_dst_src (4, 4) maps source points to destination.
    """
    R, t = T_dst_src[:3, :3], T_dst_src[:3, 3]
    ray = np.stack(
        [
            (uv_src[:, 0] - K_src[0, 2]) / K_src[0, 0],
            (uv_src[:, 1] - K_src[1, 2]) / K_src[1, 1],
            np.ones(len(uv_src)),
        ],
        axis=1,
    )
    d = ray @ R.T  # point at source depth z is t + z d in the destination frame
    lo = z_src * (1.0 - rel_tol)
    hi = z_src * (1.0 + rel_tol)
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z_lim = (MIN_FRONT_Z - t[2]) / dz  # source depth at which the ray reaches z_dst = MIN_FRONT_Z
    lo = np.where(dz > 0, np.maximum(lo, z_lim), lo)
    hi = np.where(dz < 0, np.minimum(hi, z_lim), hi)
    front = (lo <= hi) & ((dz != 0) | (t[2] >= MIN_FRONT_Z))
    lo = np.where(front, lo, 1.0)
    hi = np.where(front, hi, 1.0)
    pa = t + lo[:, None] * d
    pb = t + hi[:, None] * d
    with np.errstate(divide="ignore", invalid="ignore"):
        qa = (pa[:, :2] / pa[:, 2:3]) * K_dst[[0, 1], [0, 1]] + K_dst[:2, 2]
        qb = (pb[:, :2] / pb[:, 2:3]) * K_dst[[0, 1], [0, 1]] + K_dst[:2, 2]
    dist = _point_segment_distance(uv_dst, qa, qb)
    return np.where(front & np.isfinite(dist), dist, np.inf)


def _lookup_depth(depth: np.ndarray, uv: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InvalidInputError(f"{name} must be a (h, w) depth map, got shape {depth.shape}")
    z, ok = sample_nearest(depth, uv)
    z = z.astype(np.float64)
    ok &= np.isfinite(z) & (z > 0)
    return np.where(ok, z, 0.0), ok


def verify_matches(
    m: Matches,
    K_a: np.ndarray,
    K_b: np.ndarray,
    T_world_a: np.ndarray,
    T_world_b: np.ndarray,
    depth_a: np.ndarray | None = None,
    depth_b: np.ndarray | None = None,
    *,
    epipolar_px: float = 2.0,
    reprojection_px: float = 3.0,
    depth_rel_tol: float = 0.25,
    min_baseline: float = 1e-4,
    require_depth: bool = False,
) -> tuple[Matches, VerificationStats]:
    """Keep the matches of ``m`` (pixels of frame a and b) that agree with the known poses (and depths).

    K_a, K_b (3, 3); T_world_a, T_world_b (4, 4) camera-to-world, metres; depth_a, depth_b (h, w) z-depth
    (metres, 0 = invalid) or None. epipolar_px: Sampson threshold (or rotation-transfer threshold at zero
    baseline, ``|t| < min_baseline`` m). reprojection_px: distance to the transferred depth-interval segment,
    both ways. depth_rel_tol: relative half-width of that interval. See the module docstring.
    Returns (surviving matches, stats).
    """
    if epipolar_px <= 0 or reprojection_px <= 0 or not 0 <= depth_rel_tol < 1 or min_baseline < 0:
        raise InvalidInputError(
            "epipolar_px and reprojection_px must be > 0, depth_rel_tol in [0, 1), min_baseline >= 0"
        )
    K_a = _check_K(K_a, "K_a")
    K_b = _check_K(K_b, "K_b")
    T_world_a = validate_pose(T_world_a, "T_world_a", POSE_TOL)
    T_world_b = validate_pose(T_world_b, "T_world_b", POSE_TOL)
    uv_a = np.asarray(m.uv_a, np.float64).reshape(-1, 2)
    uv_b = np.asarray(m.uv_b, np.float64).reshape(-1, 2)
    if len(uv_a) != len(uv_b) or len(m.score) != len(uv_a):
        raise InvalidInputError(
            f"matches: uv_a {m.uv_a.shape}, uv_b {m.uv_b.shape}, score {m.score.shape} differ"
        )
    n_in = len(uv_a)
    T_b_a = relative_pose(T_world_b, T_world_a)
    baseline = float(np.linalg.norm(T_b_a[:3, 3]))
    mode = "epipolar" if baseline >= max(min_baseline, 1e-12) else "rotation"
    if n_in == 0:
        return Matches.empty(), VerificationStats(0, 0, 0, 0, mode)

    finite = np.isfinite(uv_a).all(axis=1) & np.isfinite(uv_b).all(axis=1)
    if mode == "epipolar":
        err = sampson_distance(fundamental_from_poses(K_a, K_b, T_b_a), uv_a, uv_b)
    else:
        err = rotation_transfer_distance(K_a, K_b, T_b_a[:3, :3], uv_a, uv_b)
    keep = finite & (err < epipolar_px)
    n_epi = int(keep.sum())

    skipped = np.zeros(n_in, bool)
    T_a_b = relative_pose(T_world_a, T_world_b)
    for depth, uv_src, uv_dst, K_src, K_dst, T_dst_src, nm in (
        (depth_a, uv_a, uv_b, K_a, K_b, T_b_a, "depth_a"),
        (depth_b, uv_b, uv_a, K_b, K_a, T_a_b, "depth_b"),
    ):
        if depth is None:
            continue
        idx = np.nonzero(keep)[0]
        z, ok = _lookup_depth(depth, uv_src[idx], nm)
        dist = np.full(len(idx), np.inf)
        if ok.any():
            dist[ok] = depth_interval_transfer_distance(
                uv_src[idx[ok]], z[ok], uv_dst[idx[ok]], K_src, K_dst, T_dst_src, depth_rel_tol
            )
        passed = np.where(ok, dist < reprojection_px, not require_depth)
        skipped[idx[~ok]] = True
        keep[idx] = passed
    n_rep = int(keep.sum())
    out = m.subset(keep)
    return out, VerificationStats(n_in, n_epi, n_rep, len(out), mode, int((skipped & finite).sum()))
