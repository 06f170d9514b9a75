"""A triangle mesh of the fused map: screened Poisson reconstruction (Kazhdan & Hoppe 2013) of the oriented points.

Open3D's ``create_from_point_cloud_poisson`` solves for an indicator function on an octree of depth
``depth`` (at most ``2**depth`` cells along the cloud's longest side) whose gradient matches the
normals, and extracts its iso-surface. Its cost grows with the points and the octree cells, so both are
bounded: at most ``MESH_MAX_POINTS`` input points (a seeded uniform subsample beyond) and depth
``MESH_POISSON_DEPTH``. Poisson closes every surface, also where no point was seen; vertices whose
support (Open3D's density: points that shaped them) is below the ``MESH_DENSITY_QUANTILE`` quantile are
removed with their triangles, and so are those outside the points' bounding box.
Frames: the points' frame (the world frame, metres); colours interpolated from the points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from scarf_service.errors import BackendUnavailableError, InvalidInputError

MESH_POISSON_DEPTH = 8
"""Octree depth: cells of the cloud's longest side / 256 (a 5 m room: about the default 2 cm voxel). Measured on
a voxelized 6 x 4 x 3 m box room (270 k points, this 2-core machine under load): 8 s CPU at depth 8, 20 s at 9
(40 s with 1 M points: depth 9 grows with the points, depth 8 hardly)."""
MESH_MAX_POINTS = 1_000_000
"""Input points of a mesh at most (a seeded uniform subsample beyond)."""
MESH_DENSITY_QUANTILE = 0.02
"""Vertices supported by fewer points than this quantile of all vertices are trimmed (surfaces nobody saw)."""


@dataclass(frozen=True)
class TriangleMesh:
    """vertices (V, 3) float32 metres, faces (F, 3) int32 vertex indices (counter-clockwise seen from the
    side the normals point to), colors (V, 3) uint8 RGB, normals (V, 3) float32 unit."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray


def _open3d() -> Any:
    try:
        import open3d as o3d
    except ImportError as e:  # pragma: no cover - open3d is a declared dependency (extra cpu or gpu)
        raise BackendUnavailableError(f"meshing needs open3d ({e})") from None
    return o3d


def poisson_mesh(points: np.ndarray, normals: np.ndarray, colors: np.ndarray, *, depth: int = MESH_POISSON_DEPTH,
                 max_points: int = MESH_MAX_POINTS, density_quantile: float = MESH_DENSITY_QUANTILE,
                 seed: int = 0) -> TriangleMesh:
    """Mesh of ``points`` (P, 3) with unit ``normals`` (P, 3) (oriented; zero rows are left out) and ``colors``
    (P, 3) uint8. An empty mesh for fewer than 4 usable points."""
    pts, nrm, col = np.asarray(points), np.asarray(normals), np.asarray(colors)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape or col.shape != pts.shape:
        raise InvalidInputError(f"points, normals, colors must be (P, 3), got {pts.shape}, {nrm.shape}, {col.shape}")
    if not 1 <= depth <= 12:
        raise InvalidInputError(f"depth must be in [1, 12], got {depth}")
    use = np.flatnonzero(np.any(nrm != 0, axis=1) & np.isfinite(pts).all(axis=1))
    if len(use) > max_points:
        use = np.sort(np.random.default_rng(seed).choice(use, max_points, replace=False))
    if len(use) < 4:
        return TriangleMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8),
                            np.zeros((0, 3), np.float32))
    o3d = _open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[use].astype(np.float64)))
    pc.normals = o3d.utility.Vector3dVector(nrm[use].astype(np.float64))
    pc.colors = o3d.utility.Vector3dVector(col[use].astype(np.float64) / 255.0)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, linear_fit=False)
    density = np.asarray(density)
    verts = np.asarray(mesh.vertices)
    lo, hi = pts[use].min(axis=0), pts[use].max(axis=0)
    drop = np.any((verts < lo) | (verts > hi), axis=1)
    if len(density) and density_quantile > 0:
        drop |= density < np.quantile(density, density_quantile)
    mesh.remove_vertices_by_mask(drop)
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    vcol = np.asarray(mesh.vertex_colors)
    return TriangleMesh(
        vertices=np.asarray(mesh.vertices, np.float32), faces=np.asarray(mesh.triangles, np.int32),
        colors=np.clip(np.rint(vcol * 255.0), 0, 255).astype(np.uint8) if len(vcol) else
        np.zeros((len(mesh.vertices), 3), np.uint8),
        normals=np.asarray(mesh.vertex_normals, np.float32))
