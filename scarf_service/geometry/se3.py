"""SE(3) helpers over batched numpy arrays.

Conventions: poses are camera-to-world ``T_world_cam`` (4, 4) homogeneous matrices in metres;
quaternions are ``[qx, qy, qz, qw]`` (Hamilton, scalar last), returned with ``qw >= 0``.
"""

from __future__ import annotations

import numpy as np

from scarf_service.errors import GeometryError

ORTHONORMAL_TOL = 1e-3  # real pose files (7-Scenes) are orthonormal to ~1e-4 only
QUAT_UNIT_TOL = 1e-3


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` ``[qx, qy, qz, qw]`` -> rotation matrices ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise GeometryError(f"quaternion must have 4 components [qx, qy, qz, qw], got shape {q.shape}")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` ``[qx, qy, qz, qw]``, ``qw >= 0``.

    Shepperd's method, branch-free over the batch (each candidate computed, best-conditioned chosen).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise GeometryError(f"rotation must be (..., 3, 3), got {R.shape}")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack(
        [
            np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1],
                      1 + tr], -1),
            np.stack([1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0],
                      R[..., 2, 1] - R[..., 1, 2]], -1),
            np.stack([R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1],
                      R[..., 0, 2] - R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22,
                      R[..., 1, 0] - R[..., 0, 1]], -1),
        ],
        axis=-2,
    )  # (..., 4, 4): rows are unnormalized quaternions, each well-conditioned in a different regime
    diag = np.stack([tr, m00, m11, m22], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None].repeat(4, -1), axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def normalize_quaternion(
    q: np.ndarray, tol: float = QUAT_UNIT_TOL, name: str = "orientation_xyzw"
) -> np.ndarray:
    """Check that ``q`` (4,) is finite and within ``tol`` of unit length, return it normalized."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise GeometryError(f"{name} must be 4 finite numbers [qx, qy, qz, qw], got {q.tolist()}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > tol:
        raise GeometryError(f"{name} must be a unit quaternion (|q| within {tol} of 1), |q| = {n:.6f}")
    return q / n


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` -> homogeneous pose ``(..., 4, 4)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros((*np.broadcast_shapes(R.shape[:-2], t.shape[:-1]), 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_quat_t(q_xyzw: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Quaternion ``(..., 4)`` ``[qx, qy, qz, qw]`` and position ``(..., 3)`` (metres) -> ``(..., 4, 4)``."""
    return make_pose(quat_to_rotmat(q_xyzw), t)


def pose_to_quat_t(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``(..., 4, 4)`` -> (quaternion ``(..., 4)`` xyzw, translation ``(..., 3)``)."""
    T = np.asarray(T, dtype=np.float64)
    return rotmat_to_quat(T[..., :3, :3]), T[..., :3, 3].copy()


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid poses ``(..., 4, 4)`` (uses R^T, not a general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply pose ``T`` (4, 4) to points ``p`` (N, 3) -> (N, 3) (dtype of ``p`` kept for float32)."""
    T = np.asarray(T)
    p = np.asarray(p)
    if not np.issubdtype(p.dtype, np.floating):  # integer points would truncate the rotation
        p = p.astype(np.float64)
    return p @ T[:3, :3].T.astype(p.dtype, copy=False) + T[:3, 3].astype(p.dtype, copy=False)


def relative_pose(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``T_a_b`` = inverse(T_world_a) @ T_world_b: maps points in frame b to frame a. Batched (..., 4, 4)."""
    return invert_pose(T_world_a) @ np.asarray(T_world_b, dtype=np.float64)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, in [0, π], of rotation matrices ``(..., 3, 3)``.

    atan2(sin, cos) with sin from the skew part: accurate for tiny angles, where arccos of the trace
    loses half the digits (1e-8 rad would read as 0)."""
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
                    axis=-1)
    sin = 0.5 * np.linalg.norm(skew, axis=-1)
    return np.arctan2(sin, cos)


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def validate_pose(T: np.ndarray, name: str = "T_world_cam", tol: float = ORTHONORMAL_TOL) -> np.ndarray:
    """Check pose(s) ``(..., 4, 4)``: finite, last row [0, 0, 0, 1], orthonormal rotation with det +1.

    Returns the poses as float64. Raises ``GeometryError`` naming ``name`` otherwise.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise GeometryError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise GeometryError(f"{name} contains non-finite values")
    if np.abs(T[..., 3, :] - _LAST_ROW).max(initial=0.0) > 1e-9:
        raise GeometryError(f"{name} last row must be [0, 0, 0, 1]")
    R = T[..., :3, :3]
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-2, -1))
    if np.any(err > tol):
        raise GeometryError(f"{name} rotation is not orthonormal (max |R R^T - I| = {float(err.max()):.2e})")
    if np.any(np.linalg.det(R) < 0):
        raise GeometryError(f"{name} rotation has determinant -1 (a reflection)")
    return T
