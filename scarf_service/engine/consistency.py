"""Cross-view depth consistency inside a submap: with the poses known, frame i's depth transferred into frame
j must agree with frame j's own depth there. No texture is needed, only overlapping views.

Two consumers:

- the confidence filter (``engine.filtering.choose_confidence_threshold``) asks whether low confidence
  marks inconsistent pixels, i.e. whether the confidence carries information before cutting by it;
- frame-scale optimization takes the consistent transfers as dense geometric correspondences
  (``dense_correspondences``): frames on weak texture, where feature matching finds too few matches, still
  get their scale.

The log ratio ``rho = log(z_ij / d_j)`` of the transferred z-depth ``z_ij`` (frame i's point in frame j's
camera) to frame j's depth ``d_j`` at the nearest pixel is the consistency measure. Per frame pair its
median is the pair's scale ratio (per-frame scale errors of a depth network shift it, they do not make
pixels inconsistent), so a pixel is *inconsistent* when ``|rho - median|`` exceeds a tolerance. Depth is
z-depth in metres, poses camera-to-world ``T_world_cam``, OpenCV axes, pixels at processing resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scarf_service.errors import InvalidInputError
from scarf_service.geometry.projection import unproject_pixels

MIN_Z = 1e-3
"""Transferred points nearer than this (m) to the target camera plane are ignored."""
OCCLUSION_LOG = 0.15
"""|rho - median| beyond this is an occlusion or a gross error: never a dense correspondence."""
MIN_TOLERANCE = 0.02
"""Smallest consistency tolerance on |rho - median| (2 %: the multi-view agreement of good depth)."""
MAX_TOLERANCE = 0.10
"""Largest consistency tolerance (10 %)."""


SAMPLES_PER_TRANSFER = 4000
"""About this many pixels of a frame are transferred to judge consistency (``sample_stride``)."""


def sample_stride(h: int, w: int, samples: int = SAMPLES_PER_TRANSFER) -> int:
    """Row and column stride that samples about ``samples`` of an ``(h, w)`` frame's pixels (at least 2)."""
    return max(2, round(float(np.sqrt(h * w / max(samples, 1)))))


@dataclass
class DepthTransfer:
    """Frame ``i``'s sampled valid pixels transferred into frame ``j``.

    flat_i ``(M,)`` int64 flat pixel index in frame i ``(h * w)``; uv_i, uv_j ``(M, 2)`` float64 pixels
    (uv_j where the point projects, sub-pixel; d_j is read at its nearest pixel); rho ``(M,)`` float64
    log(z_ij / d_j); only transfers landing in j's image, in front of j, on a valid pixel of j.
    """

    i: int
    j: int
    flat_i: np.ndarray
    uv_i: np.ndarray
    uv_j: np.ndarray
    rho: np.ndarray

    def __len__(self) -> int:
        return len(self.rho)

    def deviation(self) -> np.ndarray:
        """``|rho - median(rho)|`` ``(M,)``: the inconsistency with the pair's common scale ratio removed."""
        if len(self.rho) == 0:
            return self.rho.copy()
        return np.abs(self.rho - np.median(self.rho))


def _check(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T: np.ndarray) -> None:
    if depth.ndim != 3 or valid.shape != depth.shape:
        raise InvalidInputError(f"depth (N, h, w) and valid of the same shape needed, got {depth.shape}, "
                                f"{valid.shape}")
    n = depth.shape[0]
    if K.shape != (n, 3, 3) or T.shape != (n, 4, 4):
        raise InvalidInputError(f"K must be {(n, 3, 3)} and T_world_cam {(n, 4, 4)}, got {K.shape}, {T.shape}")


def transfer_depth(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, i: int, j: int,
                   *, stride: int = 3) -> DepthTransfer:
    """Transfer frame ``i``'s valid pixels (every ``stride``-th row and column) into frame ``j``.

    depth ``(N, h, w)`` z-depth (m), valid ``(N, h, w)`` bool, K ``(N, 3, 3)``, T_world_cam ``(N, 4, 4)``.
    """
    depth = np.asarray(depth)
    valid = np.asarray(valid, bool)
    K = np.asarray(K, np.float64)
    T = np.asarray(T_world_cam, np.float64)
    _check(depth, valid, K, T)
    if stride < 1:
        raise InvalidInputError(f"stride must be >= 1, got {stride}")
    _, h, w = depth.shape
    grid = np.zeros((h, w), bool)
    grid[stride // 2::stride, stride // 2::stride] = True
    flat = np.flatnonzero(grid & valid[i])
    v, u = np.divmod(flat, w)
    z = depth[i].reshape(-1)[flat].astype(np.float64)
    Kj = K[j]
    X = unproject_pixels(np.stack([u, v], axis=1), z, K[i]).T  # (3, M) camera i
    R_ji = T[j, :3, :3].T @ T[i, :3, :3]
    t_ji = T[j, :3, :3].T @ (T[i, :3, 3] - T[j, :3, 3])
    P = R_ji @ X + t_ji[:, None]
    zj = P[2]
    front = zj > MIN_Z
    with np.errstate(divide="ignore", invalid="ignore"):
        uj = Kj[0, 0] * P[0] / zj + Kj[0, 2]
        vj = Kj[1, 1] * P[1] / zj + Kj[1, 2]
    ui = np.rint(np.where(front, uj, -1.0)).astype(np.int64)
    vi = np.rint(np.where(front, vj, -1.0)).astype(np.int64)
    inb = front & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    tgt = np.where(inb, vi * w + ui, 0)
    ok = inb & valid[j].reshape(-1)[tgt]
    dj = depth[j].reshape(-1)[tgt[ok]].astype(np.float64)
    rho = np.log(zj[ok] / dj)
    uv_i = np.stack([u[ok], v[ok]], axis=1).astype(np.float64)
    uv_j = np.stack([uj[ok], vj[ok]], axis=1)
    return DepthTransfer(i, j, flat[ok], uv_i, uv_j, rho)


def neighbour_transfers(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, *,
                        stride: int = 3) -> list[DepthTransfer]:
    """Transfers between consecutive frames of a submap, both ways: (0, 1), (1, 0), (1, 2), ..."""
    n = depth.shape[0]
    out = []
    for a in range(n - 1):
        out.append(transfer_depth(depth, valid, K, T_world_cam, a, a + 1, stride=stride))
        out.append(transfer_depth(depth, valid, K, T_world_cam, a + 1, a, stride=stride))
    return out


def consistency_tolerance(transfers: list[DepthTransfer]) -> float:
    """The tolerance on ``|rho - median|`` that separates consistent from inconsistent transfers: three robust
    standard deviations (1.4826 MAD) of the pooled deviations, clipped to [MIN_TOLERANCE, MAX_TOLERANCE]."""
    dev = np.concatenate([t.deviation() for t in transfers]) if transfers else np.zeros(0)
    dev = dev[dev < OCCLUSION_LOG]
    if len(dev) == 0:
        return MIN_TOLERANCE
    return float(np.clip(3.0 * 1.4826 * np.median(dev), MIN_TOLERANCE, MAX_TOLERANCE))


def dense_correspondences(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                          pairs: list[tuple[int, int]], *, stride: int = 4, max_per_pair: int = 400,
                          seed: int = 0) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Geometric correspondences from the depth itself: for each pair (i, j), frame i's valid pixels
    transferred into j, kept where consistent (``|rho - median|`` within twice ``consistency_tolerance`` of
    all the pairs' transfers: occluded points and flying pixels would bias the scale ratio), at most
    ``max_per_pair`` (uniform subsample, deterministic in ``seed``).

    Returns (i, j, uv_i ``(M, 2)``, uv_j ``(M, 2)``) per pair with any correspondence. The pixels of j are
    where frame i's (unscaled) point lands: a transfer, not a photometric match, so it needs no texture.
    """
    rng = np.random.default_rng(seed)
    transfers = [transfer_depth(depth, valid, K, T_world_cam, i, j, stride=stride) for i, j in pairs]
    limit = min(2.0 * consistency_tolerance(transfers), OCCLUSION_LOG)
    out = []
    for t in transfers:
        keep = np.flatnonzero(t.deviation() < limit)
        if len(keep) > max_per_pair:
            keep = np.sort(rng.choice(keep, size=max_per_pair, replace=False))
        if len(keep):
            out.append((t.i, t.j, t.uv_i[keep], t.uv_j[keep]))
    return out
