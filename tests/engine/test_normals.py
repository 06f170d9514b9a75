"""Normals of world-frame clouds: unit length, perpendicular to the surface, on the side of the cameras."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.engine.normals import camera_centres, estimate_normals, orient_toward
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import make_pose


def _plane(n: int = 4000, z: float = 2.0, seed: int = 0) -> np.ndarray:
    """Points (n, 3) of the plane z = ``z`` (metres), 2 x 2 m around the origin, with 1 mm of noise."""
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-1, 1, (n, 2)), z + rng.normal(0, 1e-3, n)].astype(np.float32)


def test_plane_normals_are_unit_and_face_the_camera() -> None:
    pts = _plane()
    for cam_z, sign in ((0.0, -1.0), (5.0, 1.0)):
        nrm = estimate_normals(pts, np.array([[0.3, -0.2, cam_z]]))
        assert nrm.shape == pts.shape and nrm.dtype == np.float32
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
        assert np.all(sign * nrm[:, 2] > 0.99)  # perpendicular to the plane, on the camera's side
    radius_nrm = estimate_normals(pts, np.zeros((1, 3)), radius=0.2)
    assert np.all(radius_nrm[:, 2] < -0.99)


def test_each_point_faces_its_nearest_camera() -> None:
    """Two parallel walls, a camera in front of each: both walls' normals point to their own camera."""
    a, b = _plane(z=0.0, seed=1), _plane(z=4.0, seed=2)
    a[:, 0] -= 3.0
    b[:, 0] += 3.0
    cams = np.array([[-3.0, 0.0, 1.0], [3.0, 0.0, 3.0]])
    nrm = estimate_normals(np.concatenate([a, b]), cams)
    assert np.all(nrm[: len(a), 2] > 0.99) and np.all(nrm[len(a):, 2] < -0.99)


def test_degenerate_inputs() -> None:
    assert estimate_normals(np.zeros((2, 3), np.float32), np.zeros((1, 3))).shape == (2, 3)
    far = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], np.float32)
    lonely = estimate_normals(far, np.ones((1, 3)), radius=0.5)  # no neighbours: Open3D's default, oriented
    assert np.allclose(np.abs(lonely[:, 2]), 1.0) and np.all(lonely[:, 2] * (1.0 - far[:, 2]) > 0)
    bad = far.copy()
    bad[0] = np.nan
    assert not estimate_normals(bad, np.ones((1, 3)))[0].any()
    nrm = np.tile([0.0, 0.0, 1.0], (3, 1))
    assert np.array_equal(orient_toward(np.zeros((3, 3)), nrm, np.zeros((0, 3))), nrm)  # no camera: unchanged
    with pytest.raises(InvalidInputError, match="points"):
        estimate_normals(np.zeros((5, 2)), np.zeros((1, 3)))
    with pytest.raises(InvalidInputError, match="radius"):
        estimate_normals(_plane(10), np.zeros((1, 3)), radius=0.0)


def test_camera_centres_move_with_the_submap() -> None:
    """Cameras built around anchor A, the anchor now moved and the submap scaled by 2: the centres move as
    ``t + s R p`` of their anchor-frame position, as the points do."""
    T_cams = np.stack([make_pose(np.eye(3), np.array([x, 0.0, 0.0])) for x in (1.0, 2.0, 3.0)])
    anchor_built = T_cams[1]
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    anchor_now = make_pose(R, np.array([0.0, 0.0, 5.0]))
    got = camera_centres(T_cams, anchor_built, anchor_now, 2.0)
    assert np.allclose(got, [[0.0, -2.0, 5.0], [0.0, 0.0, 5.0], [0.0, 2.0, 5.0]])
