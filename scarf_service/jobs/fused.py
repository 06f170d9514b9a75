"""The fused global map of one map version: assembled from the done submaps, with normals, cached as a PLY in
storage; and its exports (``EXPORT_FORMATS``: a Poisson mesh, LAS, LAZ), derived from that PLY on request and
cached beside it.

Used by the ASSEMBLE job (pre-builds the PLY) and by the map service (``GET map.ply``).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Mapping
from typing import Literal

import numpy as np

from scarf_service.engine.global_map import GlobalMapAssembler
from scarf_service.engine.meshing import poisson_mesh
from scarf_service.engine.normals import VOXEL_RADIUS_FACTOR, camera_centres, estimate_normals
from scarf_service.engine.types import Submap
from scarf_service.io.las import las_bytes
from scarf_service.io.ply import map_comments, mesh_ply_bytes, ply_bytes, read_ply_cloud, read_ply_comments
from scarf_service.jobs.reads import MapReader

log = logging.getLogger("scarf.fused")
DEFAULT_VOXEL_SIZE = 0.02  # m: the fused map's default voxel (map.ply, the ASSEMBLE job, `scarf map`)
DEFAULT_CONFIDENCE_PERCENTILE = 25.0  # the fused map's default confidence filter (see engine.global_map)

#: Names the PLY record layout in the cached file names and the ETags (a file of another layout is never served
#: under this one's ETag, nor resumed into it): ``n1`` = with normals (``io.ply.PLY_DTYPE``).
PLY_LAYOUT = "n1"

ExportFormat = Literal["ply", "mesh", "las", "laz"]
#: The fused map's download formats: the point PLY, a Poisson triangle mesh (PLY), LAS 1.4, LAZ (compressed LAS).
EXPORT_FORMATS: tuple[ExportFormat, ...] = ("ply", "mesh", "las", "laz")
#: Suffix of each format's cached file name (after ``map-{tag}``).
_EXPORT_SUFFIX: dict[str, str] = {"ply": ".ply", "mesh": "-mesh.ply", "las": ".las", "laz": ".laz"}


def world_camera_centres(subs: Mapping[str, Submap], poses: Mapping[str, np.ndarray],
                         scales: Mapping[str, float]) -> np.ndarray:
    """The centres (C, 3) of every camera of ``subs``, moved with their submap's points (current anchor pose
    and scale): the viewpoints the normals of the fused map are oriented toward."""
    parts = [camera_centres(sm.T_world_cam, sm.T_world_anchor, poses[sid], scales[sid]) for sid, sm in subs.items()]
    return np.concatenate(parts) if parts else np.zeros((0, 3))


class FusedMaps:
    """Builds (or reuses) the cached fused map of a map's current version."""

    MAX_ASSEMBLERS = 16  # maps whose world-frame point caches are kept (one assembler per map: not shared)

    def __init__(self, reader: MapReader) -> None:
        self.reader = reader
        self._assemblers: OrderedDict[tuple[str, str], GlobalMapAssembler] = OrderedDict()
        self._guard = threading.Lock()

    def _assembler(self, tenant: str, map_id: str) -> GlobalMapAssembler:
        """This map's assembler (its cache of world points), the least recently used one evicted."""
        with self._guard:
            a = self._assemblers.pop((tenant, map_id), None) or GlobalMapAssembler()
            self._assemblers[(tenant, map_id)] = a
            while len(self._assemblers) > self.MAX_ASSEMBLERS:
                self._assemblers.popitem(last=False)
            return a

    def build(self, tenant: str, map_id: str, voxel_size: float | None = DEFAULT_VOXEL_SIZE,
              confidence_percentile: float = DEFAULT_CONFIDENCE_PERCENTILE) -> tuple[str, int]:
        """Assemble (or reuse) the fused map for the current version. Returns (storage key, map_version)."""
        repo = self.reader.repo
        repo.get_map(tenant, map_id)
        state = repo.get_state(tenant, map_id)
        tag = f"v{state.map_version}-vox{voxel_size or 0:g}-p{confidence_percentile:g}-{PLY_LAYOUT}"
        key = repo.cache_key(tenant, map_id, f"map-{tag}.ply")
        if repo.storage.exists(key):
            return key, state.map_version
        with repo.storage.lock(f"{tenant}/{map_id}/assemble"):
            if repo.storage.exists(key):
                return key, state.map_version
            subs, poses, scales = self.reader.world_inputs(tenant, map_id, state)
            assembler = self._assembler(tenant, map_id)
            cloud = assembler.assemble(subs, poses, scales, confidence_percentile=confidence_percentile,
                                            voxel_size=voxel_size)
            dropped = {sid: n for sid, n in assembler.stats.dropped.items() if n}
            if dropped:  # a corrupt stored submap (absurd intrinsics, pose or scale) is left out, not a 500
                log.warning("fused map: points left out (non-finite or beyond the world bound)",
                            extra={"map_id": map_id, "dropped": dropped})
            radius = VOXEL_RADIUS_FACTOR * voxel_size if voxel_size else None
            normals = estimate_normals(cloud.points, world_camera_centres(subs, poses, scales), radius=radius)
            what = f"fused map, voxel {voxel_size or 0:g} m, confidence percentile {confidence_percentile:g}"
            data = ply_bytes(cloud.points, cloud.colors, cloud.confidence, normals,
                             comments=map_comments(map_id, what, {"map_version": state.map_version}))
            repo.replace_cache(tenant, map_id, key, data)
        return key, state.map_version

    def export(self, tenant: str, map_id: str, fmt: ExportFormat, voxel_size: float | None = DEFAULT_VOXEL_SIZE,
               confidence_percentile: float = DEFAULT_CONFIDENCE_PERCENTILE) -> tuple[str, int]:
        """The fused map of the current version in ``fmt`` (built from its PLY and cached beside it when not
        cached yet). Returns (storage key, map_version)."""
        if fmt not in _EXPORT_SUFFIX:
            raise ValueError(f"unknown export format {fmt!r}")
        repo = self.reader.repo
        for _attempt in range(3):
            ply_key, version = self.build(tenant, map_id, voxel_size, confidence_percentile)
            if fmt == "ply":
                return ply_key, version
            key = ply_key.removesuffix(".ply") + _EXPORT_SUFFIX[fmt]
            if repo.storage.exists(key):
                return key, version
            with repo.storage.lock(f"{tenant}/{map_id}/assemble"):
                if repo.storage.exists(key):
                    return key, version
                if not repo.storage.exists(ply_key):  # a newer version replaced it meanwhile: build that one
                    continue
                data = self._convert(repo.storage.get_bytes(ply_key), fmt, map_id)
                repo.storage.put_bytes(key, data)
            return key, version
        raise RuntimeError(f"the fused map of {map_id} kept changing while it was exported")

    @staticmethod
    def _convert(ply: bytes, fmt: ExportFormat, map_id: str) -> bytes:
        """The fused map's PLY ``ply`` as a ``fmt`` file (mesh, las, laz)."""
        points, colors, confidence, normals = read_ply_cloud(ply)
        if normals is None:
            normals = np.zeros_like(points)
        if fmt == "mesh":
            mesh = poisson_mesh(points, normals, colors)
            comments = [c for c in read_ply_comments(ply) if not c.startswith(("confidence", "normals"))]
            comments.append("mesh screened Poisson reconstruction of the fused map's oriented points")
            return mesh_ply_bytes(mesh.vertices, mesh.faces, mesh.colors, mesh.normals, comments)
        return las_bytes(points, colors, confidence, normals, compress=fmt == "laz", system_identifier=map_id)
