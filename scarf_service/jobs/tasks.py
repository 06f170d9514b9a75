"""Job handlers: the same code runs in embedded workers and in `scarf worker` processes.

Every job is idempotent: it reads the current stored state, does its work, and writes its result
atomically under the map lock; running it twice gives the same state.
"""

from __future__ import annotations

import errno
import io
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scarf_service.config import Settings
from scarf_service.engine.config import MapConfig
from scarf_service.engine.depth.base import DepthModel, DepthPrediction
from scarf_service.engine.features import feature_plan
from scarf_service.engine.keyframes import KeyframeSelector
from scarf_service.engine.matching.base import Matcher
from scarf_service.engine.pipeline import (
    build_submap,
    feature_grid,
    needs_rebuild,
    predict_depth,
    prepare_batch,
    stored_prediction,
    submap_summary,
)
from scarf_service.engine.submap_scale import WindowKind, schedule_window
from scarf_service.engine.types import Frame, Submap
from scarf_service.errors import NotFoundError, StorageError
from scarf_service.jobs import backends, map_ops
from scarf_service.jobs.features import KeyframeFeatures
from scarf_service.jobs.fused import FusedMaps
from scarf_service.jobs.kinds import ASSEMBLE, DEPTH, MAP, SUBMAP
from scarf_service.jobs.payloads import (
    AssemblePayload,
    MapPayload,
    SubmapPayload,
    new_job,
    payload_of,
    submap_id_of,
)
from scarf_service.jobs.queue import Job, JobQueue
from scarf_service.jobs.reads import MapReader, current_pose
from scarf_service.jobs.submaps import put_submap
from scarf_service.storage.records import FailureKind, MapState, SubmapRecord
from scarf_service.storage.repository import MapRepository

log = logging.getLogger("scarf.tasks")
EventListener = Callable[[dict[str, Any]], None]  # receives {tenant, map_id, event, data}


def encode_prediction(pred: DepthPrediction, source: str, keyframe_ids: list[str],
                      timings: dict[str, float]) -> bytes:
    """A depth prediction as npz bytes: depth/confidence (N, h, w) float32, K (N, 3, 3), sky, metadata."""
    buf = io.BytesIO()
    arrays: dict[str, Any] = {"depth": np.asarray(pred.depth, np.float32),
                              "confidence": np.asarray(pred.confidence, np.float32),
                              "K": np.asarray(pred.K, np.float64)}
    if pred.sky is not None:
        arrays["sky"] = np.asarray(pred.sky, bool)
    meta = {"source": source, "keyframe_ids": keyframe_ids, "timings": timings, "diagnostics": pred.diagnostics}
    np.savez(buf, meta=np.frombuffer(json.dumps(meta, default=float).encode(), np.uint8), **arrays)
    return buf.getvalue()


def decode_prediction(data: bytes) -> tuple[DepthPrediction, str, list[str], dict[str, float]]:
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


@dataclass(frozen=True)
class SubmapDone:
    """What finishing a submap left in the map state: the map job to run next (None: none)."""

    timings: dict[str, float]
    map_version: int
    window: WindowKind | None


def median_depth_last(sm: Submap) -> float:
    """Median valid depth (m) of the submap's last frame: the adaptive selector's feedback."""
    last = sm.depth[-1]
    return float(np.median(last[last > 0])) if np.any(last > 0) else 0.0


def settled(state: MapState) -> bool:
    """The run is over (every session flushed) and no submap is in work."""
    return bool(state.sessions) and all(x.flushed for x in state.sessions.values()) and not any(
        s.state in ("pending", "processing") for s in state.submaps.values())


def next_window(state: MapState) -> WindowKind:
    """The map job after a submap is done: the whole map once the run has settled (so that the final map does
    not depend on the order in which the last jobs finished), else ``schedule_window``'s window."""
    if settled(state):
        return "all"
    return schedule_window(sum(1 for s in state.submaps.values() if s.state == "done"))


#: errno values of failures that go away by themselves (space freed, a device or server back)
TRANSIENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EAGAIN, errno.EBUSY, errno.ENOMEM,
                              errno.EMFILE, errno.ENFILE, errno.ETIMEDOUT, errno.ESTALE})


def failure_kind(exc: BaseException) -> FailureKind:
    """``transient`` for a failure of the environment that goes away by itself (storage full or failing, out of
    memory, a connection or timeout), ``permanent`` for one of the input or configuration (bad data, missing
    model weights: running again gives the same result)."""
    if isinstance(exc, StorageError | MemoryError | ConnectionError | TimeoutError):
        return "transient"
    if isinstance(exc, OSError) and exc.errno in TRANSIENT_ERRNOS:
        return "transient"
    return "permanent"


class JobRunner:
    """Dispatches jobs by kind to their handlers. One per process; uses the process backends."""

    def __init__(self, repo: MapRepository, queue: JobQueue, settings: Settings, reader: MapReader,
                 fused: FusedMaps, features: KeyframeFeatures | None = None) -> None:
        self.repo = repo
        self.queue = queue
        self.settings = settings
        self.reader = reader
        self.fused = fused
        self.features = features or KeyframeFeatures(repo)
        self.listeners: list[EventListener] = []

    def emit(self, tenant: str, map_id: str, event: str, data: dict[str, Any]) -> None:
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
        try:
            self._dispatch(job, t0)
        finally:  # a map deleted while its job ran: what the job wrote after the DELETE is removed
            self.repo.sweep_if_deleted(job.tenant, job.map_id)

    def _dispatch(self, job: Job, t0: float) -> None:
        p = payload_of(job)
        if job.kind == DEPTH and isinstance(p, SubmapPayload):
            self.predict_submap_depth(job.tenant, job.map_id, p.submap_id)
        elif job.kind == SUBMAP and isinstance(p, SubmapPayload):
            self.process_submap(job.tenant, job.map_id, p.submap_id, rebuild=p.rebuild)
        elif job.kind == MAP and isinstance(p, MapPayload):
            trajectory_version = None
            if p.trajectory_update:  # the version whose rebuild this job does (read before it looks at poses)
                trajectory_version = self.repo.get_state(job.tenant, job.map_id).trajectory_version
                self.rebuild_moved_submaps(job.tenant, job.map_id)
            self.optimize_map(job.tenant, job.map_id, p.window)
            self._map_job_applied(job, p, trajectory_version)
        elif job.kind == ASSEMBLE and isinstance(p, AssemblePayload):
            self.fused.build(job.tenant, job.map_id, p.voxel_size, p.confidence_percentile)
        else:
            raise ValueError(f"unknown job kind {job.kind!r}")
        log.info("job done", extra={"kind": job.kind, "map_id": job.map_id,
                                    "seconds": round(time.perf_counter() - t0, 3)})

    def on_failure(self, job: Job, exc: BaseException) -> None:
        """Called when a job has used up its retries: the submap becomes `failed` (marked transient or permanent,
        ``failure_kind``), the map shows the error. Raises when the state cannot be written (the executor then
        runs the job again later)."""
        msg = f"{type(exc).__name__}: {exc}"
        sid = submap_id_of(job)
        try:
            with self.repo.map_lock(job.tenant, job.map_id):
                state = self.repo.get_state(job.tenant, job.map_id)
                if sid and sid in state.submaps and state.submaps[sid].rebuilding:
                    state.submaps[sid].rebuilding = False  # the version built before the update stays
                    state.submaps[sid].error = msg
                elif sid and sid in state.submaps:
                    rec = state.submaps[sid]
                    rec.state = "failed"
                    rec.error = msg
                    rec.failure = failure_kind(exc)
                    rec.failed_at = time.time()
                state.last_error = msg
                self.repo.put_state(job.tenant, job.map_id, state)
        except NotFoundError:
            return
        self.emit(job.tenant, job.map_id, "error", {"job": job.kind, "submap_id": sid, "error": msg})

    # -- submap ----------------------------------------------------------------------------------
    def _start_submap(self, tenant: str, map_id: str, submap_id: str, rebuild: bool = False
                      ) -> SubmapRecord | None:
        """Mark the submap `processing` (one more attempt); None when it is gone or already done. A rebuild
        (``rebuild``, the record flagged ``rebuilding``) leaves a done submap `done`: its previous version stays
        in the map until the new one replaces it."""
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            srec = state.submaps.get(submap_id)
            if srec is not None and rebuild and srec.rebuilding and srec.state == "done":
                srec.attempts += 1
                self.repo.put_state(tenant, map_id, state)
                return srec
            if srec is None or srec.state == "done":
                return None  # deleted or already done (a redelivered job)
            srec.state = "processing"
            srec.attempts += 1
            self.repo.put_state(tenant, map_id, state)
        self.emit(tenant, map_id, "submap", {"submap_id": submap_id, "state": "processing"})
        return srec

    def _depth_model(self, config: MapConfig, frames: list[Frame]) -> tuple[str, DepthModel]:
        has_depth = all(f.depth is not None for f in frames)
        return backends.depth_model_for(self.settings, config.depth_source, has_depth,
                                        config.processing_resolution, config.use_pose_input)

    def predict_submap_depth(self, tenant: str, map_id: str, submap_id: str) -> None:
        """DEPTH job: depth inference for the submap's batch (GPU-bound), stored; then the SUBMAP job."""
        config = MapConfig(**self.repo.get_map(tenant, map_id).config)
        key = self.repo.depth_key(tenant, map_id, submap_id)
        srec = self._start_submap(tenant, map_id, submap_id)
        if srec is None:
            return
        if not self.repo.storage.exists(key):  # a redelivered job whose result is already stored skips this
            frames = self.reader.frames(tenant, map_id, srec.keyframe_ids)
            t0 = time.perf_counter()
            batch = prepare_batch(frames, config.processing_resolution)
            source, model = self._depth_model(config, frames)
            t1 = time.perf_counter()
            pred = predict_depth(batch, model, config.use_pose_input)
            timings = {"depth_prepare": t1 - t0, "depth": time.perf_counter() - t1}
            self.repo.storage.put_bytes(key, encode_prediction(pred, source, srec.keyframe_ids, timings))
        self.queue.enqueue(new_job(SUBMAP, tenant, map_id, SubmapPayload(submap_id)))

    def process_submap(self, tenant: str, map_id: str, submap_id: str, rebuild: bool = False) -> None:
        """SUBMAP job: matching, frame-scale optimization, fusion, from the stored depth prediction
        (computed here when there is none, e.g. a job enqueued as SUBMAP directly; with ``rebuild``, the depth
        the submap's previous version was built from); then the map job."""
        config = MapConfig(**self.repo.get_map(tenant, map_id).config)
        previous = self._previous_version(tenant, map_id, submap_id) if rebuild else None
        srec = self._start_submap(tenant, map_id, submap_id, rebuild=previous is not None)
        if srec is None:
            return
        sm = self._build_submap(tenant, map_id, srec, config, previous)
        put_submap(self.repo, tenant, map_id, sm)
        done = self._finish_submap(tenant, map_id, sm, config)
        if done is None:
            return  # the submap was deleted meanwhile
        observe_stages(done.timings)
        self.queue.record_stages(done.timings)
        self.repo.storage.delete_prefix(self.repo.depth_key(tenant, map_id, submap_id))  # the submap holds it now
        self.emit(tenant, map_id, "submap", {"submap_id": submap_id, "state": "done",
                                             "point_count": len(sm.points), "timings": done.timings})
        if done.window is not None:
            self.queue.enqueue(new_job(MAP, tenant, map_id, MapPayload(done.window)))
        else:
            self.emit(tenant, map_id, "map", {"map_version": done.map_version})

    def _previous_version(self, tenant: str, map_id: str, submap_id: str) -> Submap | None:
        """The stored submap that a rebuild starts from (None when there is none any more)."""
        srec = self.repo.get_state(tenant, map_id).submaps.get(submap_id)
        if srec is None or srec.version < 1:
            return None
        try:
            return self.reader.submap(tenant, map_id, submap_id, srec.version)
        except NotFoundError:
            return None

    def rebuild_moved_submaps(self, tenant: str, map_id: str) -> list[str]:
        """After a trajectory update: the done submaps whose frames moved relative to each other
        (``engine.pipeline.needs_rebuild``) are flagged ``rebuilding`` and get a rebuild job; their frame scales,
        solved under the old poses, carry the old baselines' error, which a rigid move would keep. The others
        only move with their anchor. Returns the ids queued."""
        config = MapConfig(**self.repo.get_map(tenant, map_id).config)
        if not config.rebuild_on_update:
            return []
        state = self.repo.get_state(tenant, map_id)
        overrides = self.repo.get_pose_overrides(tenant, map_id)
        moved = []
        for sid in state.submap_order:
            rec = state.submaps[sid]
            if rec.state != "done":
                continue
            sm = self.reader.submap(tenant, map_id, sid, rec.version)
            T_now = np.stack([current_pose(self.repo.get_keyframe(tenant, map_id, k), overrides)
                              for k in sm.keyframe_ids])
            if needs_rebuild(sm, T_now, config):
                moved.append(sid)
        if not moved:
            return []
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            queued = [sid for sid in moved if sid in state.submaps and state.submaps[sid].state == "done"]
            for sid in queued:
                state.submaps[sid].rebuilding = True
                state.submaps[sid].attempts = 0
            self.repo.put_state(tenant, map_id, state)
        for sid in queued:
            self.queue.enqueue(new_job(SUBMAP, tenant, map_id, SubmapPayload(sid, rebuild=True)))
        log.info("rebuilding submaps after a trajectory update", extra={"map_id": map_id, "submaps": len(queued)})
        return queued

    def _build_submap(self, tenant: str, map_id: str, srec: SubmapRecord, config: MapConfig,
                      previous: Submap | None = None) -> Submap:
        """Method steps 3-7 (``engine.pipeline.build_submap``) on the stored frames and depth prediction, or on
        the depth of the ``previous`` version of the submap (a rebuild)."""
        frames = self.reader.frames(tenant, map_id, srec.keyframe_ids)
        key = self.repo.depth_key(tenant, map_id, srec.submap_id)
        stored = decode_prediction(self.repo.storage.get_bytes(key)) if self.repo.storage.exists(key) else None
        if stored is not None and stored[2] != srec.keyframe_ids:
            stored = None  # not this batch (cannot happen with unique submap ids; be safe)
        if stored is None and previous is not None and previous.keyframe_ids == srec.keyframe_ids:
            source = str(previous.diagnostics.get("depth_source") or config.depth_source)
            stored = (stored_prediction(previous), source, previous.keyframe_ids, {})
        matcher = backends.matcher_for(self.settings, config.matcher) if config.frame_scale_opt else None
        # features once per keyframe: the overlap frame of the previous batch, every frame of a rebuild
        grid = feature_grid(frames, config)
        signature = feature_plan(matcher, grid, config.feature_resolution)[1] if matcher is not None else None
        known = self.features.load(tenant, map_id, srec.keyframe_ids, signature) if signature else {}
        features = dict(known)
        if stored is None:
            source, model = self._depth_model(config, frames)
            sm = build_submap(srec.submap_id, frames, config, model, matcher, d_max=srec.d_max, features=features)
        else:
            pred, source, _, depth_timings = stored
            # with a prediction build_submap runs no depth model: none is passed
            sm = build_submap(srec.submap_id, frames, config, None, matcher, d_max=srec.d_max, prediction=pred,
                              features=features)
            sm.timings.update(depth_timings)
        if signature is not None:
            self.features.save(tenant, map_id, features, signature, skip=list(known))
        sm.diagnostics["depth_source"] = source
        return sm

    def _finish_submap(self, tenant: str, map_id: str, sm: Submap, config: MapConfig) -> SubmapDone | None:
        """Under the map lock: the submap `done` with its summary, the selector's feedback, a new map version.
        None when the submap is gone."""
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            srec = state.submaps.get(sm.submap_id)
            if srec is None:
                return None
            if srec.rebuilding:  # its submap scale was solved for the frame scales of the old version
                srec.scale = 1.0
            srec.state = "done"
            srec.rebuilding = False
            srec.error = None
            srec.failure = None
            srec.failed_at = None
            srec.point_count = len(sm.points)
            srec.timings = {k: round(v, 4) for k, v in sm.timings.items()}
            srec.diagnostics = submap_summary(sm)
            srec.version += 1
            state.map_version += 1
            self._selector_feedback(state, srec.session, config, median_depth_last(sm))
            window = next_window(state) if config.submap_scale_opt else None
            self.repo.put_state(tenant, map_id, state)
        return SubmapDone(timings=srec.timings, map_version=state.map_version, window=window)

    @staticmethod
    def _selector_feedback(state: MapState, session: str, config: MapConfig, median_last: float) -> None:
        """The adaptive keyframe selector of ``session`` learns the depth of its latest batch."""
        sess = state.sessions.get(session)
        if sess is None or config.keyframe_selection != "adaptive":
            return
        sel = KeyframeSelector.from_state(config, sess.selector) if sess.selector else KeyframeSelector(config)
        sel.observe_batch(median_last)
        sess.selector = sel.state_dict()

    # -- map-level -------------------------------------------------------------------------------
    def optimize_map(self, tenant: str, map_id: str, window: WindowKind) -> None:
        """Submap-scale optimization over a window, with loop closures (see ``jobs.map_ops``)."""
        summary = map_ops.optimize_map(self.repo, self.reader, self._matcher, tenant, map_id, window,
                                       features=self.features)
        self.emit(tenant, map_id, "map", summary)

    def _matcher(self, name: str) -> Matcher:
        return backends.matcher_for(self.settings, name)

    def _map_job_applied(self, job: Job, p: MapPayload, trajectory_version: int | None = None) -> None:
        """After a map job: note the map version it left and the latest trajectory version whose moved submaps
        were rebuilt (``trajectory_version``, for a trajectory-update job; reconciliation compares both), pre-build
        the fused map after a whole-map optimization (the end of a run, a trajectory update)."""
        state = self.repo.get_state(job.tenant, job.map_id)
        key = self.repo.map_applied_key(job.tenant, job.map_id)
        if trajectory_version is None:
            before = self.repo.storage.get_json(key) if self.repo.storage.exists(key) else {}
            trajectory_version = int(before.get("trajectory_version", state.trajectory_version if before else 0))
        self.repo.storage.put_json(key, {"map_version": state.map_version, "trajectory_version": trajectory_version,
                                         "seq": job.seq, "job_id": job.job_id})
        in_work = any(s.state in ("pending", "processing") for s in state.submaps.values())
        if p.window == "all" and not in_work:  # (with submaps in work it would be stale at once)
            self.queue.enqueue(new_job(ASSEMBLE, job.tenant, job.map_id, AssemblePayload()))
