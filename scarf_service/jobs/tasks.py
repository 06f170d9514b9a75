"""Job functions: the same code runs in embedded workers and in `scarf worker` processes.

Every job is idempotent: it reads the current stored state, does its work, and writes its result
atomically under the map lock; running it twice gives the same state.
"""

from __future__ import annotations

import io
import json
import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from threading import Lock

import numpy as np

from scarf_service.config import Settings
from scarf_service.engine.config import MapConfig
from scarf_service.engine.depth.base import DepthPrediction
from scarf_service.engine.keyframes import KeyframeSelector
from scarf_service.engine.pipeline import build_submap, predict_depth, prepare_batch, submap_summary
from scarf_service.engine.types import Frame, Submap
from scarf_service.errors import NotFoundError
from scarf_service.geometry.camera import Camera
from scarf_service.geometry.se3 import pose_from_quat_t
from scarf_service.io.images import decode_confidence, decode_depth, decode_image
from scarf_service.jobs import backends
from scarf_service.jobs.kinds import ASSEMBLE, DEPTH, MAP, SUBMAP
from scarf_service.jobs.queue import Job, JobQueue
from scarf_service.storage.records import KeyframeRecord, SubmapRecord
from scarf_service.storage.repository import MapRepository

log = logging.getLogger("scarf.tasks")
DEFAULT_VOXEL_SIZE = 0.02  # m: the fused map an ASSEMBLE job pre-builds (the map.ply default)
DEFAULT_CONFIDENCE_PERCENTILE = 25.0


def depth_key(repo: MapRepository, tenant: str, map_id: str, submap_id: str) -> str:
    """Where a DEPTH job leaves its prediction for the SUBMAP job (deleted once the submap is done)."""
    return f"{repo.map_prefix(tenant, map_id)}/depth/{submap_id}.npz"


def map_applied_key(repo: MapRepository, tenant: str, map_id: str) -> str:
    """The map version the last map-level job left (read by the reconciliation pass)."""
    return f"{repo.map_prefix(tenant, map_id)}/jobs/map-applied.json"


def encode_prediction(pred: DepthPrediction, source: str, keyframe_ids: list[str], timings: dict) -> bytes:
    """A depth prediction as npz bytes: depth/confidence (N, h, w) float32, K (N, 3, 3), sky, metadata."""
    buf = io.BytesIO()
    arrays = {"depth": np.asarray(pred.depth, np.float32), "confidence": np.asarray(pred.confidence, np.float32),
              "K": np.asarray(pred.K, np.float64)}
    if pred.sky is not None:
        arrays["sky"] = np.asarray(pred.sky, bool)
    meta = {"source": source, "keyframe_ids": keyframe_ids, "timings": timings, "diagnostics": pred.diagnostics}
    np.savez(buf, meta=np.frombuffer(json.dumps(meta, default=float).encode(), np.uint8), **arrays)
    return buf.getvalue()


def decode_prediction(data: bytes) -> tuple[DepthPrediction, str, list[str], dict]:
    """Inverse of ``encode_prediction``: (prediction, depth source, keyframe ids, timings)."""
    z = np.load(io.BytesIO(data))
    meta = json.loads(z["meta"].tobytes())
    pred = DepthPrediction(depth=z["depth"], confidence=z["confidence"], K=z["K"],
                           sky=z["sky"] if "sky" in z.files else None, diagnostics=meta["diagnostics"])
    return pred, meta["source"], meta["keyframe_ids"], meta["timings"]


def observe_stages(timings: dict[str, float]) -> None:
    """Per-stage seconds of one submap into the Prometheus histogram."""
    from scarf_service.metrics import STAGE_SECONDS

    for stage, seconds in timings.items():
        STAGE_SECONDS.labels(stage=stage).observe(seconds)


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
        # (tenant, map_id, voxel_size, confidence_percentile) -> (key, version): MapService.fused_map
        self.assemble_fn: Callable[[str, str, float | None, float], tuple[str, int]] | None = None

    def emit(self, tenant: str, map_id: str, event: str, data: dict) -> None:
        for fn in list(self.listeners):
            try:
                fn({"tenant": tenant, "map_id": map_id, "event": event, "data": data})
            except Exception:
                log.exception("event listener failed")

    def __call__(self, job: Job) -> None:
        t0 = time.perf_counter()
        if not self.repo.map_exists(job.tenant, job.map_id):
            log.info("job %s: map %s is gone, nothing to do", job.job_id, job.map_id)
            return
        if job.kind == DEPTH:
            self.predict_submap_depth(job.tenant, job.map_id, job.payload["submap_id"])
        elif job.kind == SUBMAP:
            self.process_submap(job.tenant, job.map_id, job.payload["submap_id"])
        elif job.kind == MAP:
            self.optimize_map(job.tenant, job.map_id, job.payload.get("window", "latest3"))
            self._map_job_applied(job)
        elif job.kind == ASSEMBLE:
            if self.assemble_fn is None:
                raise RuntimeError("no fused-map assembler attached to this runner")
            self.assemble_fn(job.tenant, job.map_id, job.payload.get("voxel_size", DEFAULT_VOXEL_SIZE),
                             job.payload.get("confidence_percentile", DEFAULT_CONFIDENCE_PERCENTILE))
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

    def _frames(self, tenant: str, map_id: str, keyframe_ids: list[str]) -> list[Frame]:
        overrides = self.repo.get_pose_overrides(tenant, map_id)
        recs = [self.repo.get_keyframe(tenant, map_id, k) for k in keyframe_ids]
        return [self.load_frame(tenant, map_id, r, overrides) for r in recs]

    def _start_submap(self, tenant: str, map_id: str, submap_id: str) -> SubmapRecord | None:
        """Mark the submap `processing` (one more attempt); None when it is gone or already done."""
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            srec = state.submaps.get(submap_id)
            if srec is None or srec.state == "done":
                return None  # deleted or already done (a redelivered job)
            srec.state = "processing"
            srec.attempts += 1
            self.repo.put_state(tenant, map_id, state)
        self.emit(tenant, map_id, "submap", {"submap_id": submap_id, "state": "processing"})
        return srec

    def predict_submap_depth(self, tenant: str, map_id: str, submap_id: str) -> None:
        """DEPTH job: depth inference for the submap's batch (GPU-bound), stored; then the SUBMAP job."""
        mrec = self.repo.get_map(tenant, map_id)
        config = MapConfig(**mrec.config)
        key = depth_key(self.repo, tenant, map_id, submap_id)
        srec = self._start_submap(tenant, map_id, submap_id)
        if srec is None:
            return
        if not self.repo.storage.exists(key):  # a redelivered job whose result is already stored skips this
            frames = self._frames(tenant, map_id, srec.keyframe_ids)
            has_depth = all(f.depth is not None for f in frames)
            t0 = time.perf_counter()
            batch = prepare_batch(frames, config.processing_resolution)
            source, model = backends.depth_model_for(self.settings, config.depth_source, has_depth,
                                                     config.processing_resolution, config.use_pose_input)
            t1 = time.perf_counter()
            pred = predict_depth(batch, model, config.use_pose_input)
            timings = {"depth_prepare": t1 - t0, "depth": time.perf_counter() - t1}
            self.repo.storage.put_bytes(key, encode_prediction(pred, source, srec.keyframe_ids, timings))
        self.queue.enqueue(Job(kind=SUBMAP, tenant=tenant, map_id=map_id, payload={"submap_id": submap_id}))

    def process_submap(self, tenant: str, map_id: str, submap_id: str) -> None:
        """SUBMAP job: matching, frame-scale optimization, fusion, from the stored depth prediction
        (computed here when there is none, e.g. a job enqueued as SUBMAP directly)."""
        mrec = self.repo.get_map(tenant, map_id)
        config = MapConfig(**mrec.config)
        srec = self._start_submap(tenant, map_id, submap_id)
        if srec is None:
            return
        frames = self._frames(tenant, map_id, srec.keyframe_ids)
        key = depth_key(self.repo, tenant, map_id, submap_id)
        stored = decode_prediction(self.repo.storage.get_bytes(key)) if self.repo.storage.exists(key) else None
        if stored is not None and stored[2] != srec.keyframe_ids:
            stored = None  # not this batch (cannot happen with unique submap ids; be safe)
        matcher = backends.matcher_for(self.settings, config.matcher) if config.frame_scale_opt else None
        if stored is None:
            has_depth = all(f.depth is not None for f in frames)
            source, model = backends.depth_model_for(self.settings, config.depth_source, has_depth,
                                                     config.processing_resolution, config.use_pose_input)
            sm = build_submap(submap_id, frames, config, model, matcher, d_max=srec.d_max)
        else:
            pred, source, _, depth_timings = stored
            sm = build_submap(submap_id, frames, config, None, matcher, d_max=srec.d_max,  # type: ignore[arg-type]
                              prediction=pred)
            sm.timings.update(depth_timings)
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
            srec2.diagnostics = submap_summary(sm)
            srec2.version += 1
            state.map_version += 1
            sess = state.sessions.get(srec2.session)
            if sess is not None and config.keyframe_selection == "adaptive":
                sel = KeyframeSelector.from_state(config, sess.selector) if sess.selector else KeyframeSelector(config)
                sel.observe_batch(median_last)
                sess.selector = sel.state_dict()
            n_done = sum(1 for s in state.submaps.values() if s.state == "done")
            # the run is over (flushed) and this was the last submap in work: optimize the whole map, so that
            # the final map does not depend on the order in which the last jobs happened to finish
            settled = bool(state.sessions) and all(x.flushed for x in state.sessions.values()) and not any(
                s.state in ("pending", "processing") for s in state.submaps.values())
            self.repo.put_state(tenant, map_id, state)
        observe_stages(srec2.timings)
        self.queue.record_stages(srec2.timings)
        self.repo.storage.delete_prefix(key)  # the submap holds the (filtered, scaled) depth from now on
        self.emit(tenant, map_id, "submap", {"submap_id": submap_id, "state": "done",
                                             "point_count": len(sm.points), "timings": srec2.timings})
        if config.submap_scale_opt:
            window = "all" if settled else "latest10" if n_done % 5 == 0 else "latest3"
            self.queue.enqueue(Job(kind=MAP, tenant=tenant, map_id=map_id, payload={"window": window}))
        else:
            self.emit(tenant, map_id, "map", {"map_version": state.map_version})

    # -- fused map -------------------------------------------------------------------------------
    def _map_job_applied(self, job: Job) -> None:
        """After a map job: note the map version it left (reconciliation compares), pre-build the fused map
        after a whole-map optimization (the end of a run, a trajectory update)."""
        state = self.repo.get_state(job.tenant, job.map_id)
        self.repo.storage.put_json(map_applied_key(self.repo, job.tenant, job.map_id),
                                   {"map_version": state.map_version, "seq": job.seq, "job_id": job.job_id})
        in_work = any(s.state in ("pending", "processing") for s in state.submaps.values())
        if job.payload.get("window") == "all" and not in_work:  # (with submaps in work it would be stale at once)
            self.queue.enqueue(Job(kind=ASSEMBLE, tenant=job.tenant, map_id=job.map_id, payload={}))


    # -- map-level -------------------------------------------------------------------------------
    def optimize_map(self, tenant: str, map_id: str, window: str) -> None:
        """Submap-scale optimization over a window, with loop closures (see ``jobs.map_ops``)."""
        from scarf_service.jobs.map_ops import optimize_map

        summary = optimize_map(self, tenant, map_id, window)
        self.emit(tenant, map_id, "map", summary)

    def _anchor_pose(self, tenant: str, map_id: str, sm: Submap, overrides: dict) -> np.ndarray:
        if sm.anchor_keyframe_id in overrides:
            return np.asarray(overrides[sm.anchor_keyframe_id], np.float64).reshape(4, 4)
        rec = self.repo.get_keyframe(tenant, map_id, sm.anchor_keyframe_id)
        return current_pose(rec, overrides)
