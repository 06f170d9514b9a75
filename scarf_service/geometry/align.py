"""Least-squares similarity alignment (Umeyama 1991) and batched Sim(3) helpers.

A Sim(3) transform maps ``p -> s * R @ p + t`` and is stored as a (4, 4) matrix
``[[s R, t], [0, 0, 0, 1]]``; batched helpers accept ``(..., 4, 4)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scarf_service.errors import GeometryError

#: Spread (RMS distance from the centroid) below which points count as coincident, relative to
#: their distance from the origin (floor 1 unit).
COINCIDENT_RTOL = 1e-10
#: Ratio of the second to the first singular value of the centred points below which they count as
#: collinear (rotation about the line undetermined); also applied to the cross-covariance.
COLLINEAR_RTOL = 1e-6


@dataclass(frozen=True)
class Sim3Result:
    """``dst ≈ s * R @ src + t``. ``s`` > 0 (1.0 when fitted without scale), ``R`` (3, 3), ``t`` (3,)."""

    s: float
    R: np.ndarray
    t: np.ndarray

    @property
    def matrix(self) -> np.ndarray:
        """The transform as a (4, 4) Sim(3) matrix ``[[s R, t], [0, 1]]``."""
        return sim3_matrix(self.s, self.R, self.t)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Transform points ``(N, 3)`` -> ``(N, 3)`` float64."""
        return self.s * (np.asarray(p, dtype=np.float64) @ self.R.T) + self.t


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True, weights: np.ndarray | None = None
) -> Sim3Result:
    """Similarity (or rigid) transform minimizing ``Σ w_i ‖dst_i − (s R src_i + t)‖²``.

    ``src``, ``dst``: corresponding points ``(N, 3)`` in any consistent unit; ``weights``: ``(N,)``
    non-negative (default all 1; the weighted means and covariances replace Umeyama's 1/n sums).
    Follows S. Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE TPAMI 13(4), 1991: means eqs. (34)-(35), source variance eq. (36),
    cross-covariance Σ_xy eq. (38) with SVD U D Vᵀ, reflection guard S eq. (39)/(43), rotation
    R = U S Vᵀ eq. (40), translation t = μ_y − c R μ_x eq. (41), scale c = tr(D S) / σ_x² eq. (42).
    With ``with_scale=False``, ``s = 1`` (the rigid Kabsch/Arun solution).

    Raises ``GeometryError`` for N < 3, mismatched shapes, non-finite values, bad weights, or
    degenerate input (coincident or collinear points in ``src`` or ``dst``: rotation not unique).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape != src.shape:
        raise GeometryError(f"umeyama needs src and dst of one shape (N, 3), got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise GeometryError(f"umeyama needs at least 3 point pairs, got {n}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise GeometryError("umeyama: src/dst contain non-finite values")
    if weights is None:
        w = np.full(n, 1.0 / n)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise GeometryError(f"umeyama weights must be finite, >= 0, shape ({n},), got shape {w.shape}")
        wsum = float(w.sum())
        if np.count_nonzero(w) < 3 or wsum <= 0:
            raise GeometryError("umeyama needs at least 3 point pairs with positive weight")
        w = w / wsum

    mu_x = w @ src  # eq. (34)
    mu_y = w @ dst  # eq. (35)
    xc = src - mu_x
    yc = dst - mu_y
    sigma_x2 = float(w @ np.einsum("ij,ij->i", xc, xc))  # eq. (36)
    _check_spread(xc, w, float(np.abs(src).max()), "src")
    _check_spread(yc, w, float(np.abs(dst).max()), "dst")

    cov = (yc * w[:, None]).T @ xc  # Σ_xy, eq. (38)
    U, D, Vt = np.linalg.svd(cov)
    if D[1] <= COLLINEAR_RTOL * D[0]:
        raise GeometryError("umeyama: degenerate correspondence (cross-covariance has rank < 2)")
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # eqs. (39)/(43): refuse a reflection
        S[2] = -1.0
    R = (U * S) @ Vt  # eq. (40)
    s = float((D * S).sum() / sigma_x2) if with_scale else 1.0  # eq. (42)
    if not s > 0:
        raise GeometryError(f"umeyama: fitted scale is not positive ({s:.3g}); inconsistent correspondences")
    t = mu_y - s * R @ mu_x  # eq. (41)
    return Sim3Result(s=s, R=R, t=t)


def _check_spread(centred: np.ndarray, w: np.ndarray, magnitude: float, name: str) -> None:
    """Raise ``GeometryError`` when weighted centred points ``(N, 3)`` are coincident or collinear."""
    sv = np.linalg.svd(centred * np.sqrt(w)[:, None], compute_uv=False)
    if sv[0] <= COINCIDENT_RTOL * max(1.0, magnitude):
        raise GeometryError(f"umeyama: {name} points are coincident (no spread)")
    if sv[1] <= COLLINEAR_RTOL * sv[0]:
        raise GeometryError(f"umeyama: {name} points are collinear; rotation about the line is undetermined")


def sim3_matrix(s: np.ndarray | float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Scales ``(...)``, rotations ``(..., 3, 3)``, translations ``(..., 3)`` -> Sim(3) ``(..., 4, 4)``."""
    s = np.asarray(s, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(s.shape, R.shape[:-2], t.shape[:-1])
    S = np.zeros((*batch, 4, 4))
    S[..., :3, :3] = s[..., None, None] * R
    S[..., :3, 3] = t
    S[..., 3, 3] = 1.0
    return S


def sim3_scale(S: np.ndarray) -> np.ndarray:
    """Scale ``(...)`` of Sim(3) matrices ``(..., 4, 4)`` (cube root of det of the 3x3 block)."""
    return np.cbrt(np.linalg.det(np.asarray(S, dtype=np.float64)[..., :3, :3]))


def sim3_inverse(S: np.ndarray) -> np.ndarray:
    """Inverse of Sim(3) matrices ``(..., 4, 4)``: ``p -> (1/s) Rᵀ (p − t)`` (no general inverse)."""
    S = np.asarray(S, dtype=np.float64)
    s = sim3_scale(S)
    A = S[..., :3, :3]
    Ainv = np.swapaxes(A, -1, -2) / (s * s)[..., None, None]  # (sR)^-1 = Rᵀ / s = (sR)ᵀ / s²
    out = np.zeros_like(S)
    out[..., :3, :3] = Ainv
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Ainv, S[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def sim3_compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A ∘ B`` for Sim(3) matrices ``(..., 4, 4)`` (apply B first), broadcast over the batch."""
    return np.asarray(A, dtype=np.float64) @ np.asarray(B, dtype=np.float64)


def sim3_apply(S: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a Sim(3) matrix ``(4, 4)`` to points ``(N, 3)`` -> ``(N, 3)`` float64."""
    S = np.asarray(S, dtype=np.float64)
    if S.shape != (4, 4):
        raise GeometryError(f"sim3_apply needs one (4, 4) transform, got {S.shape}")
    p = np.asarray(p, dtype=np.float64)
    return p @ S[:3, :3].T + S[:3, 3]
