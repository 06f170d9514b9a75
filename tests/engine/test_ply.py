"""PLY writer/reader: exact round trip, standard header, Open3D reads it, atomic writes."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from scarf_service.errors import InvalidInputError, StorageError
from scarf_service.io.ply import (
    CONFIDENCE_MEANING,
    PLY_DTYPE,
    map_comments,
    mesh_ply_bytes,
    ply_bytes,
    ply_header,
    read_ply,
    read_ply_cloud,
    read_ply_comments,
    write_ply,
    write_ply_stream,
)


def _cloud(n: int = 1000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8),
            rng.uniform(0, 5, n).astype(np.float32))


def test_round_trip_bytes_path_and_stream(tmp_path: Path) -> None:
    pts, col, conf = _cloud()
    data = ply_bytes(pts, col, conf)
    assert PLY_DTYPE.itemsize == 31
    assert len(data) == len(ply_header(len(pts))) + 31 * len(pts)
    for src in (data, memoryview(data)):
        p2, c2, f2 = read_ply(src)
        assert np.array_equal(p2, pts) and np.array_equal(c2, col) and np.array_equal(f2, conf)
    path = tmp_path / "map.ply"
    size = write_ply(path, pts, col, conf)
    assert size == len(data) and path.read_bytes() == data
    assert [p.name for p in tmp_path.iterdir()] == ["map.ply"]  # no temp file left behind
    buf = io.BytesIO()
    assert write_ply_stream(buf, pts, col, conf) == len(data) and buf.getvalue() == data
    p3, c3, f3 = read_ply(path)
    assert np.array_equal(p3, pts) and np.array_equal(c3, col) and np.array_equal(f3, conf)


def test_header_is_standard() -> None:
    head = ply_header(7).decode("ascii").splitlines()
    assert head[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "element vertex 7" in head and head[-1] == "end_header"
    props = [ln for ln in head if ln.startswith("property")]
    assert props == ["property float x", "property float y", "property float z", "property float nx",
                     "property float ny", "property float nz", "property uchar red", "property uchar green",
                     "property uchar blue", "property float confidence"]


def _unit(n: int, seed: int = 1) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def test_normals_and_comments_round_trip() -> None:
    pts, col, conf = _cloud(50)
    nrm = _unit(50)
    comments = map_comments("m-0123456789ab", "fused map, voxel 0.02 m", {"map_version": 7})
    data = ply_bytes(pts, col, conf, nrm, comments=comments)
    p2, c2, f2, n2 = read_ply_cloud(data)
    assert np.array_equal(p2, pts) and np.array_equal(c2, col) and np.array_equal(f2, conf)
    assert n2 is not None and np.array_equal(n2, nrm)
    got = read_ply_comments(data)
    assert got == comments
    assert "map_id m-0123456789ab" in got and "map_version 7" in got and "units metres" in got
    assert any(c.startswith("frame world") and "T_world_cam" in c for c in got)
    assert f"confidence {CONFIDENCE_MEANING}" in got
    assert read_ply_cloud(ply_bytes(pts))[3] is not None and not read_ply_cloud(ply_bytes(pts))[3].any()
    with pytest.raises(InvalidInputError, match="normals"):
        ply_bytes(pts, normals=nrm[:3])
    with pytest.raises(InvalidInputError, match="one ASCII line"):
        ply_header(1, ["two\nlines"])


def test_open3d_reads_normals_and_meshes(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    pts, col, conf = _cloud(40)
    nrm = _unit(40)
    path = tmp_path / "n.ply"
    path.write_bytes(ply_bytes(pts, col, conf, nrm))
    pc = o3d.io.read_point_cloud(str(path))
    assert pc.has_normals() and np.allclose(np.asarray(pc.normals), nrm, atol=1e-6)
    faces = np.array([[0, 1, 2], [1, 3, 2]], np.int32)
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    mesh_path = tmp_path / "mesh.ply"
    mesh_path.write_bytes(mesh_ply_bytes(verts, faces, np.full((4, 3), 200, np.uint8),
                                         np.tile([0.0, 0.0, 1.0], (4, 1)).astype(np.float32), ["a mesh"]))
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    assert np.array_equal(np.asarray(mesh.triangles), faces) and np.allclose(np.asarray(mesh.vertices), verts)
    assert np.allclose(np.asarray(mesh.vertex_colors), 200 / 255.0)
    with pytest.raises(InvalidInputError, match="face indices"):
        mesh_ply_bytes(verts, faces + 3, np.zeros((4, 3), np.uint8), np.zeros((4, 3), np.float32))


def test_open3d_reads_it(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    pts, col, conf = _cloud(500)
    path = tmp_path / "o3d.ply"
    write_ply(path, pts, col, conf)
    pc = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(pc.points), pts)
    assert np.allclose(np.asarray(pc.colors), col / 255.0, atol=1e-6)
    # ... and we read what Open3D writes (binary, no confidence: read as 1).
    out = tmp_path / "from_o3d.ply"
    o3d.io.write_point_cloud(str(out), pc, write_ascii=False)
    p2, c2, f2 = read_ply(out)
    assert np.allclose(p2, pts) and np.array_equal(c2, col) and np.all(f2 == 1)


def test_defaults_empty_and_errors(tmp_path: Path) -> None:
    pts, _, _ = _cloud(10)
    p, c, f = read_ply(ply_bytes(pts))
    assert np.array_equal(p, pts) and not c.any() and np.all(f == 1)
    p, c, f = read_ply(ply_bytes(np.zeros((0, 3), np.float32)))
    assert p.shape == (0, 3) and c.shape == (0, 3) and f.shape == (0,)
    with pytest.raises(InvalidInputError, match="points"):
        ply_bytes(np.zeros((4, 2)))
    with pytest.raises(InvalidInputError, match="colors"):
        ply_bytes(pts, np.zeros((10, 3), np.float32))
    with pytest.raises(InvalidInputError, match="truncated"):
        read_ply(ply_bytes(pts)[:-5])
    with pytest.raises(InvalidInputError, match="not a PLY"):
        read_ply(b"hello")
    with pytest.raises(InvalidInputError, match="binary_little_endian"):
        read_ply(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    with pytest.raises(StorageError):
        write_ply(tmp_path / "missing_dir" / "x.ply", pts)
    # A failed write leaves the previous file intact.
    good = tmp_path / "keep.ply"
    write_ply(good, pts)
    before = good.read_bytes()
    with pytest.raises(InvalidInputError):
        write_ply(good, pts, confidence=np.ones(3, np.float32))
    assert good.read_bytes() == before
