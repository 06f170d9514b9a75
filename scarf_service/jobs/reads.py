"""The read model of a map: stored keyframes as engine frames, current poses, loaded submaps.

Shared by the job handlers (``jobs.tasks``, ``jobs.map_ops``), the fused-map builder and the map service;
it only reads storage (through ``MapRepository``); of the job layer it uses only the process backends
(the rectifier) and the submap codec.
"""

from __future__ import annotations

from collections import OrderedDict
from threading import Lock

import numpy as np

from scarf_service.engine.types import Frame, Submap
from scarf_service.geometry.camera import Camera
from scarf_service.geometry.se3 import pose_from_quat_t
from scarf_service.io.images import decode_confidence, decode_depth, decode_image
from scarf_service.jobs import backends
from scarf_service.jobs.submaps import get_submap
from scarf_service.storage.records import KeyframeRecord, MapState
from scarf_service.storage.repository import CONFIDENCE_BLOB, DEPTH_BLOB, MapRepository

PoseOverrides = dict[str, np.ndarray]  # keyframe id -> (4, 4) T_world_cam from trajectory updates
SUBMAP_CACHE_SIZE = 64  # loaded submaps a process keeps at most
SUBMAP_CACHE_BYTES = 64 * 1024 * 1024  # ... and at most this many bytes of their arrays (memory stays bounded)


def submap_nbytes(sm: Submap) -> int:
    """Bytes of a submap's arrays."""
    return sum(int(v.nbytes) for v in vars(sm).values() if isinstance(v, np.ndarray))


class SubmapCache:
    """A small LRU of loaded submaps keyed by (tenant, map, submap, version), bounded in count and in bytes."""

    def __init__(self, capacity: int = SUBMAP_CACHE_SIZE, max_bytes: int = SUBMAP_CACHE_BYTES) -> None:
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.nbytes = 0
        self._d: OrderedDict[tuple[str, str, str, int], tuple[Submap, int]] = OrderedDict()
        self._lock = Lock()

    def get(self, repo: MapRepository, tenant: str, map_id: str, sid: str, version: int) -> Submap:
        key = (tenant, map_id, sid, version)
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key][0]
        sm = get_submap(repo, tenant, map_id, sid)
        size = submap_nbytes(sm)
        with self._lock:
            if key not in self._d:
                self._d[key] = (sm, size)
                self.nbytes += size
            while self._d and (len(self._d) > self.capacity or self.nbytes > self.max_bytes):
                self.nbytes -= self._d.popitem(last=False)[1][1]
        return sm


def current_pose(rec: KeyframeRecord, overrides: PoseOverrides) -> np.ndarray:
    """The keyframe's current T_world_cam (4, 4): the latest trajectory update, else the uploaded pose."""
    if rec.keyframe_id in overrides:
        return np.asarray(overrides[rec.keyframe_id], np.float64).reshape(4, 4)
    return pose_from_quat_t(np.asarray(rec.orientation_xyzw), np.asarray(rec.position))


class MapReader:
    """Frames, poses and submaps of stored maps (one per process: it holds the submap cache)."""

    def __init__(self, repo: MapRepository, cache: SubmapCache | None = None) -> None:
        self.repo = repo
        self.cache = cache or SubmapCache()

    def load_frame(self, tenant: str, map_id: str, rec: KeyframeRecord, overrides: PoseOverrides) -> Frame:
        """A stored keyframe as an engine Frame: decoded, rectified to pinhole, current pose."""
        blob = self.repo.get_keyframe_blob
        image = decode_image(blob(tenant, map_id, rec.keyframe_id, f"image.{rec.image_ext}"))
        depth = conf = None
        if rec.has_depth:
            depth = decode_depth(blob(tenant, map_id, rec.keyframe_id, DEPTH_BLOB), rec.depth_scale)
        if rec.has_confidence:
            conf = decode_confidence(blob(tenant, map_id, rec.keyframe_id, CONFIDENCE_BLOB))
        cam = Camera.from_dict(rec.camera.model_dump())
        r = backends.rectifier().rectify(cam, image, depth, conf)
        return Frame(keyframe_id=rec.keyframe_id, timestamp=rec.timestamp, image=r.image, K=r.K,
                     T_world_cam=current_pose(rec, overrides), depth=r.depth, confidence=r.confidence,
                     session=rec.session)

    def frames(self, tenant: str, map_id: str, keyframe_ids: list[str]) -> list[Frame]:
        """The keyframes ``keyframe_ids`` as frames, in that order, with their current poses."""
        overrides = self.repo.get_pose_overrides(tenant, map_id)
        recs = [self.repo.get_keyframe(tenant, map_id, k) for k in keyframe_ids]
        return [self.load_frame(tenant, map_id, r, overrides) for r in recs]

    def submap(self, tenant: str, map_id: str, submap_id: str, version: int) -> Submap:
        return self.cache.get(self.repo, tenant, map_id, submap_id, version)

    def anchor_pose(self, tenant: str, map_id: str, sm: Submap, overrides: PoseOverrides) -> np.ndarray:
        """The current T_world_cam (4, 4) of the submap's anchor keyframe."""
        if sm.anchor_keyframe_id in overrides:
            return np.asarray(overrides[sm.anchor_keyframe_id], np.float64).reshape(4, 4)
        rec = self.repo.get_keyframe(tenant, map_id, sm.anchor_keyframe_id)
        return current_pose(rec, overrides)

    def world_inputs(self, tenant: str, map_id: str, state: MapState
                     ) -> tuple[dict[str, Submap], dict[str, np.ndarray], dict[str, float]]:
        """The done submaps of ``state`` with their anchor poses (4, 4) and scales, keyed by submap id."""
        overrides = self.repo.get_pose_overrides(tenant, map_id)
        subs: dict[str, Submap] = {}
        poses: dict[str, np.ndarray] = {}
        scales: dict[str, float] = {}
        for sid in state.submap_order:
            rec = state.submaps[sid]
            if rec.state != "done":
                continue
            sm = self.submap(tenant, map_id, sid, rec.version)
            subs[sid] = sm
            poses[sid] = self.anchor_pose(tenant, map_id, sm, overrides)
            scales[sid] = rec.scale
        return subs, poses, scales
