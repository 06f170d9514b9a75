"""The fused global map of one map version: assembled from the done submaps, cached as a PLY in storage.

Used by the ASSEMBLE job (pre-builds it) and by the map service (``GET map.ply``).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict

from scarf_service.engine.global_map import GlobalMapAssembler
from scarf_service.io.ply import ply_bytes
from scarf_service.jobs.reads import MapReader

log = logging.getLogger("scarf.fused")
DEFAULT_VOXEL_SIZE = 0.02  # m: the fused map's default voxel (map.ply, the ASSEMBLE job, `scarf map`)
DEFAULT_CONFIDENCE_PERCENTILE = 25.0  # the fused map's default confidence filter (see engine.global_map)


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
        tag = f"v{state.map_version}-vox{voxel_size or 0:g}-p{confidence_percentile:g}"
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
            data = ply_bytes(cloud.points, cloud.colors, cloud.confidence)
            repo.replace_cache(tenant, map_id, key, data)
        return key, state.map_version
