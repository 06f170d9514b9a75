"""SE(3) helpers against scipy's Rotation and exact constructions."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scarf_service.errors import GeometryError
from scarf_service.geometry.se3 import (
    invert_pose,
    make_pose,
    normalize_quaternion,
    pose_from_quat_t,
    pose_to_quat_t,
    quat_to_rotmat,
    relative_pose,
    rotation_angle,
    rotmat_to_quat,
    transform_points,
    validate_pose,
)


def _near_180(n: int, seed: int) -> Rotation:
    """Rotations by π − ε about random axes, ε from 0 to 1e-3 (the hard branch of rotmat_to_quat)."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    eps = np.r_[0.0, 1e-12, 1e-8, rng.uniform(0, 1e-3, n - 3)]
    return Rotation.from_rotvec(axes * (np.pi - eps)[:, None])


def _same_quat(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    """Quaternions equal up to the sign ambiguity q ~ -q."""
    d = np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))
    assert d.max() < atol, d.max()


@pytest.mark.parametrize(
    "rots", [Rotation.random(500, random_state=0), _near_180(200, 1)], ids=["random", "near180"]
)
def test_quaternion_round_trips_match_scipy(rots: Rotation) -> None:
    q = rots.as_quat()  # scipy is [x, y, z, w] as well
    R = rots.as_matrix()
    np.testing.assert_allclose(quat_to_rotmat(q), R, atol=1e-14)
    q2 = rotmat_to_quat(R)
    assert np.all(q2[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q2, axis=1), 1.0, atol=1e-15)
    _same_quat(q2, q, 1e-12)
    np.testing.assert_allclose(quat_to_rotmat(q2), R, atol=1e-14)
    np.testing.assert_allclose(rotation_angle(R), rots.magnitude(), atol=1e-12)


def test_quaternion_batched_shapes_and_identity() -> None:
    q = Rotation.random(12, random_state=3).as_quat().reshape(3, 4, 4)
    assert quat_to_rotmat(q).shape == (3, 4, 3, 3)
    assert rotmat_to_quat(quat_to_rotmat(q)).shape == (3, 4, 4)
    np.testing.assert_array_equal(rotmat_to_quat(np.eye(3)), [0.0, 0.0, 0.0, 1.0])
    with pytest.raises(GeometryError):
        quat_to_rotmat(np.ones(3))
    with pytest.raises(GeometryError):
        rotmat_to_quat(np.eye(4))


def test_rotation_angle_tiny_and_pi() -> None:
    for a in (1e-9, 1e-6, 0.5, np.pi - 1e-7, np.pi):
        R = Rotation.from_rotvec([0.0, a, 0.0]).as_matrix()
        assert rotation_angle(R) == pytest.approx(a, rel=1e-6, abs=1e-15)


def test_pose_helpers_round_trip() -> None:
    rng = np.random.default_rng(5)
    rots = Rotation.random(8, random_state=5)
    t = rng.normal(size=(8, 3))
    T = pose_from_quat_t(rots.as_quat(), t)
    np.testing.assert_allclose(T[:, :3, :3], rots.as_matrix(), atol=1e-14)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (8, 4)))
    q, t2 = pose_to_quat_t(T)
    _same_quat(q, rots.as_quat(), 1e-12)
    np.testing.assert_allclose(t2, t)
    np.testing.assert_allclose(invert_pose(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-14)
    np.testing.assert_allclose(invert_pose(T), np.linalg.inv(T), atol=1e-12)
    T_a_b = relative_pose(T[0], T[1])
    np.testing.assert_allclose(T[0] @ T_a_b, T[1], atol=1e-14)
    p = rng.normal(size=(20, 3))
    np.testing.assert_allclose(transform_points(T[0], p), p @ T[0, :3, :3].T + T[0, :3, 3], atol=1e-14)
    assert transform_points(T[0], p.astype(np.float32)).dtype == np.float32
    # Integer points are promoted (not truncated through an integer rotation).
    pi = np.array([[1, 2, 3]])
    np.testing.assert_allclose(transform_points(T[0], pi), pi @ T[0, :3, :3].T + T[0, :3, 3], atol=1e-14)
    assert make_pose(np.eye(3), np.zeros((5, 3))).shape == (5, 4, 4)


def test_validate_pose_accepts_good_and_refuses_bad() -> None:
    T = pose_from_quat_t(Rotation.random(random_state=2).as_quat(), [1.0, 2.0, 3.0])
    out = validate_pose(T)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, T)
    validate_pose(np.stack([T, np.eye(4)]))
    nonfinite = T.copy()
    nonfinite[0, 3] = np.nan
    inf = T.copy()
    inf[1, 1] = np.inf
    sheared = T.copy()
    sheared[:3, :3] = sheared[:3, :3] @ np.array([[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    scaled = T.copy()
    scaled[:3, :3] *= 1.01
    reflection = T.copy()
    reflection[:3, 0] *= -1
    last_row = T.copy()
    last_row[3, 0] = 0.1
    cases = {
        "non-finite": [nonfinite, inf],
        "orthonormal": [sheared, scaled],
        "reflection": [reflection],
        "last row": [last_row],
    }
    for message, poses in cases.items():
        for bad in poses:
            with pytest.raises(GeometryError, match=message):
                validate_pose(bad, name="T_world_cam")
            with pytest.raises(GeometryError, match=message):
                validate_pose(np.stack([T, bad]))  # one bad pose in a batch is enough
    with pytest.raises(GeometryError, match=r"T_x must have shape"):
        validate_pose(np.eye(3), name="T_x")
    # Orthonormality tolerance: a 1e-6 perturbation passes at the default 1e-4 tolerance.
    tiny = T.copy()
    tiny[0, 0] += 1e-6
    validate_pose(tiny)
    with pytest.raises(GeometryError):
        validate_pose(tiny, tol=1e-8)


def test_normalize_quaternion_tolerance() -> None:
    q = Rotation.random(random_state=4).as_quat()
    np.testing.assert_allclose(normalize_quaternion(q * (1 + 5e-4)), q, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(normalize_quaternion(q * (1 - 9e-4))), 1.0, atol=1e-15)
    for bad in (q * 1.01, q * 0.99, np.zeros(4)):
        with pytest.raises(GeometryError, match="unit quaternion"):
            normalize_quaternion(bad)
    normalize_quaternion(q * 1.01, tol=0.02)
    for bad in (np.r_[q[:3], np.nan], q[:3], np.r_[q, 0.0]):
        with pytest.raises(GeometryError, match="orientation_xyzw must be 4 finite"):
            normalize_quaternion(bad)
    with pytest.raises(GeometryError, match="my_q"):
        normalize_quaternion(np.ones(3), name="my_q")
