"""Vectorized projection and unprojection for the ``Camera`` models (OpenCV camera axes, pixels).

- ``pinhole``: u = fx·X/Z + cx.
- ``opencv`` (radial-tangential, as ``cv2.projectPoints``): with x = X/Z, y = Y/Z, r² = x² + y²,
  x_d = x(1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²), y_d likewise with p1/p2 swapped.
- ``fisheye`` (Kannala-Brandt, as ``cv2.fisheye``): θ = angle between the ray and the optical axis,
  θ_d = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸), (x_d, y_d) = θ_d · (X, Y) / √(X² + Y²). θ is computed with
  ``atan2`` so rays beyond 90° project too (OpenCV's ``atan(r)`` agrees wherever Z > 0).

A projection is ``valid`` where the distortion map is injective: in front of the camera for the
perspective models, inside the radius / angle where the radial polynomial is still increasing.
Inverse distortion uses vectorized Newton iterations.
"""

from __future__ import annotations

import numpy as np

from scarf_service.errors import GeometryError
from scarf_service.geometry.camera import Camera

#: Points with camera-frame z at or below this (metres) do not project with perspective models.
MIN_DEPTH = 1e-9
#: Newton iterations for the inverse distortion, and the normalized-coordinate residual that counts as
#: converged (1e-12 ≈ 1e-9 px for focal lengths of a few hundred pixels).
NEWTON_ITERS = 30
NEWTON_TOL = 1e-12


def _coeffs(camera: Camera, n: int) -> np.ndarray:
    """The distortion coefficients padded with zeros to ``n`` entries (float64)."""
    d = np.zeros(n)
    d[: len(camera.distortion)] = camera.distortion
    return d


def _first_positive_root(poly_low_to_high: np.ndarray, upper: float) -> float:
    """Smallest real root in (0, upper) of a polynomial given lowest degree first, else ``upper``."""
    c = np.trim_zeros(np.asarray(poly_low_to_high, np.float64), "b")
    if len(c) <= 1:
        return upper
    roots = np.roots(c[::-1])
    real = roots[np.abs(roots.imag) < 1e-12].real
    real = real[(real > 0) & (real < upper)]
    return float(real.min()) if len(real) else upper


def max_valid_radius2(camera: Camera) -> float:
    """``opencv`` model: largest r² = x² + y² (normalized coordinates) below which the radial map
    r ↦ r(1 + k1r² + k2r⁴ + k3r⁶) is still increasing (inf when it always is)."""
    k1, k2, _, _, k3 = _coeffs(camera, 5)
    # d/dr [r + k1 r³ + k2 r⁵ + k3 r⁷] = 1 + 3k1 r² + 5k2 r⁴ + 7k3 r⁶, a polynomial in r².
    return _first_positive_root(np.array([1.0, 3 * k1, 5 * k2, 7 * k3]), np.inf)


def max_valid_angle(camera: Camera) -> float:
    """``fisheye`` model: largest θ (radians, ≤ π) below which θ ↦ θ_d(θ) is still increasing."""
    k = _coeffs(camera, 4)
    # dθ_d/dθ = 1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸, a polynomial in θ².
    t2 = _first_positive_root(np.array([1.0, 3 * k[0], 5 * k[1], 7 * k[2], 9 * k[3]]), np.pi**2)
    return float(np.sqrt(t2))


def _radtan(camera: Camera, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Radial-tangential distortion of normalized coordinates ``(N,)`` -> distorted ``(N,)``."""
    k1, k2, p1, p2, k3 = _coeffs(camera, 5)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    return x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy


def _theta_d(camera: Camera, theta: np.ndarray) -> np.ndarray:
    k1, k2, k3, k4 = _coeffs(camera, 4)
    t2 = theta * theta
    return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def project(camera: Camera, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``(N, 3)`` (metres, or any ray directions) -> (pixels ``(N, 2)`` float64,
    valid ``(N,)`` bool). Invalid entries hold finite but meaningless pixels (or NaN behind a
    perspective camera); mask them with ``valid``."""
    p = np.asarray(p_cam, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"project needs camera points of shape (N, 3), got {p.shape}")
    X, Y, Z = p[:, 0], p[:, 1], p[:, 2]
    if camera.model == "fisheye":
        rho = np.hypot(X, Y)
        theta = np.arctan2(rho, Z)
        td = _theta_d(camera, theta)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(rho > 0, td / np.where(rho > 0, rho, 1.0), 1.0 / np.where(Z > 0, Z, 1.0))
        xd, yd = X * scale, Y * scale
        valid = (theta < max_valid_angle(camera)) & np.isfinite(theta) & ((rho > 0) | (Z > 0))
    else:
        valid = Z > MIN_DEPTH
        with np.errstate(divide="ignore", invalid="ignore"):
            zi = np.where(valid, 1.0 / np.where(valid, Z, 1.0), np.nan)
        x, y = X * zi, Y * zi
        if camera.model == "opencv" and any(camera.distortion):
            xd, yd = _radtan(camera, x, y)
            valid &= x * x + y * y < max_valid_radius2(camera)
        else:
            xd, yd = x, y
    uv = np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], axis=-1)
    return uv, valid & np.isfinite(uv).all(axis=1)


def _undistort_radtan(
    camera: Camera, xd: np.ndarray, yd: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Invert radial-tangential distortion by Newton's method (2x2 Jacobian per point, vectorized).
    -> (x, y, converged) each ``(N,)``."""
    k1, k2, p1, p2, k3 = _coeffs(camera, 5)
    x, y = xd.copy(), yd.copy()
    for _ in range(NEWTON_ITERS):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r²
        fx_, fy_ = _radtan(camera, x, y)
        ex, ey = fx_ - xd, fy_ - yd
        if float(np.max(np.abs(ex) + np.abs(ey), initial=0.0)) < NEWTON_TOL:
            break
        a = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        d = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        det = a * d - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (d * ex - b * ey) / det
            dy = (a * ey - b * ex) / det
        ok = np.isfinite(dx) & np.isfinite(dy)
        x = np.where(ok, x - dx, x)
        y = np.where(ok, y - dy, y)
    fx_, fy_ = _radtan(camera, x, y)
    res = np.abs(fx_ - xd) + np.abs(fy_ - yd)
    conv = (res < 1e3 * NEWTON_TOL) & (x * x + y * y < max_valid_radius2(camera))
    return x, y, conv


def _undistort_theta(camera: Camera, td: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert θ_d(θ) on [0, θ_max], where it is increasing: Newton's method safeguarded by a bracket
    (a step leaving the bracket bisects it instead), vectorized -> (θ, converged) each ``(N,)``."""
    k1, k2, k3, k4 = _coeffs(camera, 4)
    tmax = max_valid_angle(camera)
    lo = np.zeros_like(td)
    hi = np.full_like(td, tmax)
    theta = np.clip(td, 0.0, tmax)
    for _ in range(2 * NEWTON_ITERS):
        t2 = theta * theta
        err = _theta_d(camera, theta) - td
        if float(np.max(np.abs(err), initial=0.0)) < NEWTON_TOL:
            break
        lo = np.where(err < 0, theta, lo)
        hi = np.where(err > 0, theta, hi)
        deriv = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        with np.errstate(divide="ignore", invalid="ignore"):
            newton = theta - err / deriv
        inside = np.isfinite(newton) & (newton > lo) & (newton < hi)
        theta = np.where(inside, newton, 0.5 * (lo + hi))
    conv = np.abs(_theta_d(camera, theta) - td) < 1e3 * NEWTON_TOL
    return theta, conv & (theta < tmax)


def unproject_valid(camera: Camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(N, 2)`` -> (camera-frame ray directions ``(N, 3)`` float64, valid ``(N,)``).

    Rays have z = 1 for ``pinhole``/``opencv`` and unit norm for ``fisheye`` (which reaches beyond
    90°). ``valid`` is False where the inverse distortion has no solution inside the injective
    domain (pixels outside the lens's image circle, beyond the fold of the radial polynomial)."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise GeometryError(f"unproject needs pixels of shape (N, 2), got {uv.shape}")
    xd = (uv[:, 0] - camera.cx) / camera.fx
    yd = (uv[:, 1] - camera.cy) / camera.fy
    finite = np.isfinite(xd) & np.isfinite(yd)
    xd = np.where(finite, xd, 0.0)
    yd = np.where(finite, yd, 0.0)
    if camera.model == "fisheye":
        td = np.hypot(xd, yd)
        theta, conv = _undistort_theta(camera, td)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(td > 0, np.sin(theta) / np.where(td > 0, td, 1.0), 1.0)
        rays = np.stack([xd * s, yd * s, np.cos(theta)], axis=-1)
        return rays, conv & finite
    if camera.model == "opencv" and any(camera.distortion):
        x, y, conv = _undistort_radtan(camera, xd, yd)
    else:
        x, y, conv = xd, yd, np.ones(len(xd), bool)
    return np.stack([x, y, np.ones_like(x)], axis=-1), conv & finite


def unproject(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` -> camera-frame ray directions ``(N, 3)`` (z = 1 for ``pinhole``/``opencv``,
    unit norm for ``fisheye``). See ``unproject_valid`` for the validity mask."""
    return unproject_valid(camera, uv)[0]
