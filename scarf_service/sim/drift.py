"""Pose drift simulator for loop-closure scenarios (odometry-like drift that grows along the path).

Model (seeded, vectorized over frames): with step lengths ``l_k = |p_k - p_{k-1}|`` (GT), a yaw random
walk ``ψ_k = Σ_{j<=k} N(0, yaw_sigma² · l_j)`` about the world up axis and a translation random walk
``b_k = Σ_{j<=k} N(0, trans_sigma² · l_j)`` per axis; optionally a log-scale random walk
``σ_k = Σ N(0, scale_sigma² · l_j)`` (monocular scale drift). The drifted camera centre integrates the
GT steps rotated by the drifted yaw and scaled:
``p'_k = p_0 + Σ_{j<=k} e^{σ_j} R_up(ψ_j)(p_j - p_{j-1}) + b_k`` and ``R'_k = R_up(ψ_k) R_k``.
Frame 0 is unchanged. So the error after ``d`` metres has a standard
deviation ≈ ``trans_sigma · sqrt(d)`` per axis plus the lever arm of the yaw error.
"""

from __future__ import annotations

import numpy as np

from scarf_service.errors import InvalidInputError

#: Up axis of our worlds (OpenCV-style, y down): rotations about y are yaw.
DEFAULT_UP = (0.0, -1.0, 0.0)


def axis_angle_rotmat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) of ``angle`` (N,) radians about one unit ``axis`` (3,) (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.asarray(angle, np.float64)[:, None, None]
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * (Kx @ Kx)


def simulate_drift(T_world_cam: np.ndarray, *, seed: int, trans_sigma: float = 0.01, yaw_sigma: float = 0.002,
                   scale_sigma: float = 0.0, up: tuple[float, float, float] = DEFAULT_UP) -> np.ndarray:
    """GT poses (N, 4, 4) -> drifted poses (N, 4, 4) (see the module docstring).

    ``trans_sigma``: m / sqrt(m) of translation random walk per axis; ``yaw_sigma``: rad / sqrt(m);
    ``scale_sigma``: log-scale / sqrt(m). Same ``seed`` -> same drift.
    """
    T = np.asarray(T_world_cam, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise InvalidInputError(f"simulate_drift needs finite poses (N, 4, 4), got {T.shape}")
    if min(trans_sigma, yaw_sigma, scale_sigma) < 0:
        raise InvalidInputError("drift sigmas must be >= 0")
    n = len(T)
    if n == 0:
        return T.copy()
    rng = np.random.default_rng(seed)
    p = T[:, :3, 3]
    steps = np.diff(p, axis=0)  # (N-1, 3)
    sq = np.sqrt(np.linalg.norm(steps, axis=1))[:, None]  # sqrt of step length (m)
    yaw = np.concatenate([[0.0], np.cumsum(rng.normal(0.0, 1.0, n - 1) * sq[:, 0] * yaw_sigma)])
    walk = rng.normal(0.0, 1.0, (n - 1, 3)) * sq * trans_sigma
    bias = np.concatenate([np.zeros((1, 3)), np.cumsum(walk, axis=0)])
    logs = np.concatenate([[0.0], np.cumsum(rng.normal(0.0, 1.0, n - 1) * sq[:, 0] * scale_sigma)])
    Ryaw = axis_angle_rotmat(np.asarray(up), yaw)  # (N, 3, 3)
    moved = np.exp(logs[1:])[:, None] * np.einsum("nij,nj->ni", Ryaw[1:], steps)
    p_d = p[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(moved, axis=0)]) + bias
    out = T.copy()
    out[:, :3, :3] = Ryaw @ T[:, :3, :3]
    out[:, :3, 3] = p_d
    return out
