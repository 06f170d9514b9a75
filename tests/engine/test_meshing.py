"""The Poisson mesh of oriented points and the LAS / LAZ export."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.engine.meshing import poisson_mesh
from scarf_service.errors import InvalidInputError
from scarf_service.io.las import las_bytes


def _sphere(n: int = 6000, r: float = 0.5, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (n, 3) on a sphere of radius ``r`` m around (1, 2, 3), outward unit normals, colours."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    col = np.clip((v + 1) * 127, 0, 255).astype(np.uint8)
    return (np.array([1.0, 2.0, 3.0]) + r * v).astype(np.float32), v.astype(np.float32), col


def test_poisson_mesh_of_a_sphere() -> None:
    pytest.importorskip("open3d")
    pts, nrm, col = _sphere()
    mesh = poisson_mesh(pts, nrm, col, depth=6)
    assert len(mesh.faces) > 100 and mesh.faces.dtype == np.int32 and mesh.faces.max() < len(mesh.vertices)
    radius = np.linalg.norm(mesh.vertices - [1.0, 2.0, 3.0], axis=1)
    assert np.all(np.abs(radius - 0.5) < 0.05)  # on the sphere, within about a cell of depth 6
    assert mesh.colors.shape == mesh.vertices.shape and mesh.colors.dtype == np.uint8
    outward = np.einsum("ij,ij->i", mesh.normals, (mesh.vertices - [1.0, 2.0, 3.0]) / radius[:, None])
    assert np.median(outward) > 0.9  # the mesh's normals follow the points' orientation
    capped = poisson_mesh(pts, nrm, col, depth=5, max_points=500)
    assert len(capped.faces) > 0
    empty = poisson_mesh(pts[:3], nrm[:3], col[:3])
    assert empty.vertices.shape == (0, 3) and empty.faces.shape == (0, 3)
    no_normals = poisson_mesh(pts, np.zeros_like(nrm), col)  # points without a normal are not used
    assert len(no_normals.faces) == 0
    with pytest.raises(InvalidInputError, match="depth"):
        poisson_mesh(pts, nrm, col, depth=20)


@pytest.mark.parametrize("compress", [False, True])
def test_las_round_trip(compress: bool) -> None:
    laspy = pytest.importorskip("laspy")
    pts, nrm, col = _sphere(500)
    pts[0] = [-120.25, 40.5, 1e3]  # a wide extent: still 0.1 mm steps
    conf = np.random.default_rng(1).uniform(0, 9, 500).astype(np.float32)
    data = las_bytes(pts, col, conf, nrm, compress=compress, system_identifier="m-0123456789ab")
    assert data[:4] == b"LASF"
    las = laspy.read(__import__("io").BytesIO(data))
    assert las.header.version.major == 1 and las.header.version.minor == 4 and las.header.point_format.id == 7
    assert las.header.system_identifier.rstrip("\0") == "m-0123456789ab"
    assert len(las.points) == 500 and bool(las.header.are_points_compressed) == compress
    xyz = np.c_[las.x, las.y, las.z]
    assert np.allclose(xyz, pts, atol=1e-4 + 1e-6 * np.abs(pts))  # within the 0.1 mm step of float32 input
    assert np.array_equal(np.asarray(las.red), col[:, 0].astype(np.uint16) * 257)
    assert np.array_equal(np.asarray(las.confidence), conf)
    assert np.allclose(np.c_[las.normal_x, las.normal_y, las.normal_z], nrm)
