"""Job functions: the same code runs in embedded workers and in `scarf worker` processes.

Every job is idempotent: it reads the current stored state, does its work, and writes its result
atomically under the map lock; running it twice gives the same state.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from threading import Lock

import numpy as np

from scarf_service.config import Settings
from scarf_service.engine.config import MapConfig
from scarf_service.engine.keyframes import KeyframeSelector
from scarf_service.engine.pipeline import build_submap
from scarf_service.engine.submap_scale import optimize_submap_scales, overlap_link, window_ids
from scarf_service.engine.types import Frame, Submap
from scarf_service.errors import NotFoundError
from scarf_service.geometry.camera import Camera
from scarf_service.geometry.se3 import pose_from_quat_t
from scarf_service.io.images import decode_confidence, decode_depth, decode_image
from scarf_service.jobs import backends
from scarf_service.jobs.kinds import MAP, SUBMAP
from scarf_service.jobs.queue import Job, JobQueue
from scarf_service.storage.records import KeyframeRecord
from scarf_service.storage.repository import MapRepository

log = logging.getLogger("scarf.tasks")


class SubmapCache:
    """A small LRU of loaded submaps keyed by (tenant, map, submap, version)."""

    def __init__(self, capacity: int = 64) -> None:
        self.capacity = capacity
        self._d: OrderedDict[tuple, Submap] = OrderedDict()
        self._lock = Lock()

    def get(self, repo: MapRepository, tenant: str, map_id: str, sid: str, version: int) -> Submap:
        key = (tenant, map_id, sid, version)
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        sm = repo.get_submap(tenant, map_id, sid)
        with self._lock:
            self._d[key] = sm
            while len(self._d) > self.capacity:
                self._d.popitem(last=False)
        return sm


def current_pose(rec: KeyframeRecord, overrides: dict[str, list[float]]) -> np.ndarray:
    """The keyframe's current T_world_cam (4, 4): the latest trajectory update, else the uploaded pose."""
    if rec.keyframe_id in overrides:
        return np.asarray(overrides[rec.keyframe_id], np.float64).reshape(4, 4)
    return pose_from_quat_t(np.asarray(rec.orientation_xyzw), np.asarray(rec.position))


class JobRunner:
    """Dispatches jobs by kind. One per process; holds the submap cache and uses the process backends."""

    def __init__(self, repo: MapRepository, queue: JobQueue, settings: Settings) -> None:
        self.repo = repo
        self.queue = queue
        self.settings = settings
        self.cache = SubmapCache()
        self.listeners: list = []  # callables(event: dict) for live events

    def emit(self, tenant: str, map_id: str, event: str, data: dict) -> None:
        for fn in list(self.listeners):
            try:
                fn({"tenant": tenant, "map_id": map_id, "event": event, "data": data})
            except Exception:  # noqa: BLE001 - a broken listener must not fail the job
                log.exception("event listener failed")

    def __call__(self, job: Job) -> None:
        t0 = time.perf_counter()
        if not self.repo.map_exists(job.tenant, job.map_id):
            log.info("job %s: map %s is gone, nothing to do", job.job_id, job.map_id)
            return
        if job.kind == SUBMAP:
            self.process_submap(job.tenant, job.map_id, job.payload["submap_id"])
        elif job.kind == MAP:
            self.optimize_map(job.tenant, job.map_id, job.payload.get("window", "latest3"))
        else:
            raise ValueError(f"unknown job kind {job.kind!r}")
        log.info("job done", extra={"kind": job.kind, "map_id": job.map_id,
                                    "seconds": round(time.perf_counter() - t0, 3)})

    def on_failure(self, job: Job, exc: BaseException) -> None:
        """Called when a job has used up its retries: the submap becomes `failed`, the map shows the error."""
        msg = f"{type(exc).__name__}: {exc}"
        try:
            with self.repo.map_lock(job.tenant, job.map_id):
                state = self.repo.get_state(job.tenant, job.map_id)
                sid = job.payload.get("submap_id")
                if sid and sid in state.submaps:
                    state.submaps[sid].state = "failed"
                    state.submaps[sid].error = msg
                state.last_error = msg
                self.repo.put_state(job.tenant, job.map_id, state)
        except NotFoundError:
            return
        self.emit(job.tenant, job.map_id, "error", {"job": job.kind, "submap_id": job.payload.get("submap_id"),
                                                    "error": msg})

    # -- submap ----------------------------------------------------------------------------------
    def load_frame(self, tenant: str, map_id: str, rec: KeyframeRecord, overrides: dict) -> Frame:
        """A stored keyframe as an engine Frame: decoded, rectified to pinhole, current pose."""
        image = decode_image(self.repo.get_keyframe_blob(tenant, map_id, rec.keyframe_id, f"image.{rec.image_ext}"))
        depth = conf = None
        if rec.has_depth:
            depth = decode_depth(self.repo.get_keyframe_blob(tenant, map_id, rec.keyframe_id, "depth.bin"),
                                 rec.depth_scale)
        if rec.has_confidence:
            conf = decode_confidence(self.repo.get_keyframe_blob(tenant, map_id, rec.keyframe_id, "confidence.bin"))
        cam = Camera.from_dict(rec.camera.model_dump())
        r = backends.rectifier().rectify(cam, image, depth, conf)
        return Frame(keyframe_id=rec.keyframe_id, timestamp=rec.timestamp, image=r.image, K=r.K,
                     T_world_cam=current_pose(rec, overrides), depth=r.depth, confidence=r.confidence,
                     session=rec.session)

    def process_submap(self, tenant: str, map_id: str, submap_id: str) -> None:
        mrec = self.repo.get_map(tenant, map_id)
        config = MapConfig(**mrec.config)
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            srec = state.submaps.get(submap_id)
            if srec is None or srec.state == "done":
                return  # deleted or already done (a redelivered job)
            srec.state = "processing"
            srec.attempts += 1
            self.repo.put_state(tenant, map_id, state)
        self.emit(tenant, map_id, "submap", {"submap_id": submap_id, "state": "processing"})
        overrides = self.repo.get_pose_overrides(tenant, map_id)
        recs = [self.repo.get_keyframe(tenant, map_id, k) for k in srec.keyframe_ids]
        frames = [self.load_frame(tenant, map_id, r, overrides) for r in recs]
        has_depth = all(f.depth is not None for f in frames)
        source, model = backends.depth_model_for(self.settings, config.depth_source, has_depth,
                                                 config.processing_resolution, config.use_pose_input)
        matcher = backends.matcher_for(self.settings, config.matcher) if config.frame_scale_opt else None
        sm = build_submap(submap_id, frames, config, model, matcher, d_max=srec.d_max)
        sm.diagnostics["depth_source"] = source
        self.repo.put_submap(tenant, map_id, sm)
        last = sm.depth[-1]
        median_last = float(np.median(last[last > 0])) if np.any(last > 0) else 0.0
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            srec2 = state.submaps.get(submap_id)
            if srec2 is None:
                return
            srec2.state = "done"
            srec2.error = None
            srec2.point_count = len(sm.points)
            srec2.timings = {k: round(v, 4) for k, v in sm.timings.items()}
            srec2.diagnostics = sm.diagnostics
            srec2.version += 1
            state.map_version += 1
            sess = state.sessions.get(srec2.session)
            if sess is not None and config.keyframe_selection == "adaptive":
                sel = KeyframeSelector.from_state(config, sess.selector) if sess.selector else KeyframeSelector(config)
                sel.observe_batch(median_last)
                sess.selector = sel.state_dict()
            n_done = sum(1 for s in state.submaps.values() if s.state == "done")
            self.repo.put_state(tenant, map_id, state)
        self.emit(tenant, map_id, "submap", {"submap_id": submap_id, "state": "done",
                                             "point_count": len(sm.points), "timings": srec2.timings})
        if config.submap_scale_opt:
            window = "latest10" if n_done % 5 == 0 else "latest3"
            self.queue.enqueue(Job(kind=MAP, tenant=tenant, map_id=map_id, payload={"window": window}))
        else:
            self.emit(tenant, map_id, "map", {"map_version": state.map_version})

    # -- map-level -------------------------------------------------------------------------------
    def optimize_map(self, tenant: str, map_id: str, window: str) -> None:
        """Submap-scale optimization over a window of done submaps (serialized per map by the map lock)."""
        mrec = self.repo.get_map(tenant, map_id)
        config = MapConfig(**mrec.config)
        with self.repo.storage.lock(f"{tenant}/{map_id}/optimize"):
            state = self.repo.get_state(tenant, map_id)
            overrides = self.repo.get_pose_overrides(tenant, map_id)
            done = [s for s in state.submap_order if state.submaps[s].state == "done"]
            if len(done) < 2:
                return
            ids = window_ids(done, window)  # type: ignore[arg-type]
            subs = {s: self.cache.get(self.repo, tenant, map_id, s, state.submaps[s].version) for s in done}
            links = []
            by_session: dict[str, list[str]] = {}
            for s in done:
                by_session.setdefault(state.submaps[s].session, []).append(s)
            want = set(ids)
            for chain in by_session.values():
                for a, b in zip(chain[:-1], chain[1:], strict=True):
                    if a in want or b in want:
                        link = overlap_link(subs[a], subs[b], max_points=config.submap_overlap_points)
                        if link is not None:
                            links.append(link)
            poses = {s: self._anchor_pose(tenant, map_id, subs[s], overrides) for s in done}
            scales = {s: state.submaps[s].scale for s in done}
            res = optimize_submap_scales(poses, scales, links, window=ids, huber_k=config.huber_k)
            with self.repo.map_lock(tenant, map_id):
                state = self.repo.get_state(tenant, map_id)
                for s, v in res.scales.items():
                    if s in state.submaps:
                        state.submaps[s].scale = float(v)
                state.scales_version += 1
                state.map_version += 1
                self.repo.put_state(tenant, map_id, state)
        self.emit(tenant, map_id, "map", {"map_version": state.map_version, "window": window,
                                          "optimized": res.optimized})

    def _anchor_pose(self, tenant: str, map_id: str, sm: Submap, overrides: dict) -> np.ndarray:
        if sm.anchor_keyframe_id in overrides:
            return np.asarray(overrides[sm.anchor_keyframe_id], np.float64).reshape(4, 4)
        rec = self.repo.get_keyframe(tenant, map_id, sm.anchor_keyframe_id)
        return current_pose(rec, overrides)
