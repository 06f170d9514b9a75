"""Per-point normals of a world-frame cloud, oriented toward the cameras that saw it.

Normals come from Open3D's principal-component estimate over each point's neighbourhood (the ``k``
nearest points, within ``radius`` metres when given), computed in its C++ threads. PCA gives a line,
not a side: each normal is then flipped to point toward the nearest camera centre among the cameras of
the cloud (a scene seen from one side gets every normal on that side; for a surface seen from both
sides the nearest camera is a proxy for "a camera that saw it"). Frames: the points and the camera
centres in one frame (the world frame, metres); the normals are unit vectors in that frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scarf_service.errors import BackendUnavailableError, InvalidInputError
from scarf_service.geometry.se3 import invert_pose

NORMAL_NEIGHBOURS = 16
"""Neighbours of a point in its normal's PCA (Open3D's ``max_nn``)."""
VOXEL_RADIUS_FACTOR = 3.0
"""On a voxelized cloud, neighbours are searched within this many voxel sizes (about 28 voxels of a plane)."""


def _open3d() -> Any:
    try:
        import open3d as o3d
    except ImportError as e:  # pragma: no cover - open3d is a declared dependency (extra cpu or gpu)
        raise BackendUnavailableError(f"normal estimation needs open3d ({e})") from None
    return o3d


def orient_toward(points: np.ndarray, normals: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """``normals`` (P, 3) flipped where they point away from the nearest of ``cameras`` (C, 3) camera
    centres, same frame as ``points`` (P, 3). Returns (P, 3) float32; with no camera, or for a non-finite point,
    unchanged."""
    pts, nrm = np.asarray(points, np.float64), np.asarray(normals, np.float32).copy()
    cams = np.asarray(cameras, np.float64).reshape(-1, 3)
    if len(cams) == 0 or len(pts) == 0:
        return nrm
    ok = np.flatnonzero(np.isfinite(pts).all(axis=1))
    _, nearest = cKDTree(cams).query(pts[ok], k=1, workers=-1)
    towards = cams[nearest] - pts[ok]
    away = ok[np.einsum("ij,ij->i", nrm[ok].astype(np.float64), towards) < 0]
    nrm[away] *= -1.0
    return nrm


def estimate_normals(points: np.ndarray, cameras: np.ndarray, *, radius: float | None = None,
                     neighbours: int = NORMAL_NEIGHBOURS) -> np.ndarray:
    """Unit normals (P, 3) float32 of ``points`` (P, 3) metres, oriented toward the nearest of ``cameras``
    (C, 3) camera centres (same frame). ``radius``: metres, the neighbourhood bound (None: the ``neighbours``
    nearest, however far). A non-finite point gets (0, 0, 0); one with fewer than 3 neighbours within ``radius``
    keeps Open3D's default, (0, 0, 1) oriented."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError(f"points must be (P, 3), got {pts.shape}")
    if radius is not None and not (np.isfinite(radius) and radius > 0):
        raise InvalidInputError(f"radius must be finite and > 0, got {radius}")
    if neighbours < 3:
        raise InvalidInputError(f"neighbours must be >= 3, got {neighbours}")
    out = np.zeros((len(pts), 3), np.float32)
    if len(pts) < 3:
        return out
    o3d = _open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, np.float64)))
    param = o3d.geometry.KDTreeSearchParamKNN(neighbours) if radius is None else \
        o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=neighbours)
    pc.estimate_normals(search_param=param, fast_normal_computation=True)
    nrm = np.asarray(pc.normals, np.float64)
    length = np.linalg.norm(nrm, axis=1)
    ok = np.isfinite(length) & (length > 0.5) & np.isfinite(pts).all(axis=1)
    out[ok] = (nrm[ok] / length[ok, None]).astype(np.float32)
    return orient_toward(pts, out, cameras)


def camera_centres(T_world_cam: np.ndarray, T_world_anchor_built: np.ndarray, T_world_anchor: np.ndarray,
                   scale: float) -> np.ndarray:
    """The centres (N, 3) float64 of a submap's cameras ``T_world_cam`` (N, 4, 4) (as built, camera-to-world)
    moved with its points: into the anchor frame of ``T_world_anchor_built`` (4, 4), then out through the
    current anchor pose ``T_world_anchor`` (4, 4) and ``scale``, as ``t + scale R p``."""
    T = np.asarray(T_world_cam, np.float64).reshape(-1, 4, 4)
    inv = invert_pose(np.asarray(T_world_anchor_built, np.float64))
    local = T[:, :3, 3] @ inv[:3, :3].T + inv[:3, 3]
    now = np.asarray(T_world_anchor, np.float64)
    return scale * local @ now[:3, :3].T + now[:3, 3]
