"""The map service: every operation the HTTP layer and the CLI offer, over storage and the job queue."""

from __future__ import annotations

import base64
import contextlib
import errno
import hashlib
import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from scarf_service.config import Settings
from scarf_service.engine.batching import SubmapBatcher
from scarf_service.engine.config import MapConfig
from scarf_service.engine.keyframes import KeyframeSelector
from scarf_service.engine.normals import camera_centres, estimate_normals
from scarf_service.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    ScarfError,
    StorageError,
    dotted,
    validation_message,
)
from scarf_service.geometry.se3 import pose_from_quat_t
from scarf_service.io.images import (
    UnsupportedFormatError,
    check_pixels,
    decode_confidence,
    decode_depth,
    sniff_format,
    verify_file,
)
from scarf_service.io.ply import map_comments, ply_bytes
from scarf_service.io.trajectory import format_tum
from scarf_service.jobs.fused import DEFAULT_CONFIDENCE_PERCENTILE, DEFAULT_VOXEL_SIZE, ExportFormat, FusedMaps
from scarf_service.jobs.ingest import Group, GroupCommitter, Upload
from scarf_service.jobs.kinds import DEPTH, MAP
from scarf_service.jobs.payloads import MapPayload, SubmapPayload, new_job
from scarf_service.jobs.queue import Job, JobQueue
from scarf_service.jobs.quotas import Limits, TenantQuotas
from scarf_service.jobs.reads import MapReader, current_pose
from scarf_service.jobs.reconcile import has_room, reconcile_map, retry_failed, stalled_submaps
from scarf_service.schemas import (
    JobCounts,
    KeyframeCounts,
    KeyframeMeta,
    KeyframeOut,
    MapStatus,
    SubmapCounts,
    SubmapOut,
    TrajectoryUpdate,
    check_id,
)
from scarf_service.storage.records import (
    CameraRecord,
    KeyframeRecord,
    LoopRecord,
    MapRecord,
    MapState,
    SessionState,
    SubmapRecord,
)
from scarf_service.storage.repository import CONFIDENCE_BLOB, DEPTH_BLOB, MapRepository, image_blob

log = logging.getLogger("scarf.service")
BACKPRESSURE_RETRY_S = 5  # Retry-After of a 503 when the work queue is full
#: how old a remote queue's depth count may be when an upload group is checked against SCARF_MAX_QUEUE_DEPTH
QUEUE_DEPTH_MAX_AGE_S = 0.25
DEFAULT_PAGE = 100  # maps per page of the map list
MAX_PAGE = 1000
MAX_CACHED_SELECTORS = 4096  # keyframe selectors kept between uploads (one per robot session)


def encode_cursor(created_at: float, map_id: str) -> str:
    """An opaque page cursor: the (created_at, map_id) of the last map of a page."""
    return base64.urlsafe_b64encode(json.dumps([created_at, map_id]).encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[float, str]:
    """Inverse of ``encode_cursor``; InvalidInputError for anything else."""
    try:
        created_at, map_id = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
        return float(created_at), str(map_id)
    except Exception:
        raise InvalidInputError("cursor is not one this server returned") from None


REPLACE_HINT = "to replace a keyframe whose submaps failed, send it with If-Match: the ETag of GET keyframe"


class PreconditionFailedError(ScarfError):
    """An ``If-Match`` that does not match the stored keyframe (HTTP 412)."""


class BackpressureError(ScarfError):
    """The depth work queue is over its limit: retry later."""

    def __init__(self, retry_after: int) -> None:
        super().__init__(f"the work queue is full; retry in {retry_after} s")
        self.retry_after = retry_after


@dataclass
class UploadResult:
    created: bool
    out: KeyframeOut


def _store_error(e: BaseException) -> BaseException:
    """What a failed store answers (a fresh exception per upload: several threads raise it)."""
    if isinstance(e, ScarfError):
        return type(e)(str(e)) if isinstance(e, StorageError) else e
    if isinstance(e, OSError):
        return StorageError("storage is full (no space left on device)" if e.errno == errno.ENOSPC
                            else f"cannot store keyframe: {e.strerror}")
    return StorageError(f"cannot store keyframe: {e}")


def _config_error(e: ValidationError) -> InvalidInputError:
    return InvalidInputError(validation_message(e.errors(), lambda loc: dotted(loc or ("config",), "config")))


class MapService:
    """Maps for tenants. Thread-safe; several processes may share one storage (locks are flock)."""

    def __init__(self, repo: MapRepository, queue: JobQueue, settings: Settings, reader: MapReader,
                 fused: FusedMaps) -> None:
        self.repo = repo
        self.queue = queue
        self.settings = settings
        self.reader = reader
        self.fused = fused
        self._configs: dict[tuple[str, str], tuple[MapRecord, MapConfig]] = {}
        self._commits = GroupCommitter()
        # per (tenant, map, session): (config, selector, the state_dict it produced); valid only while the session's
        # state holds that very dict (a state read from storage, or a failed group, rebuilds the selector)
        self._selectors: dict[tuple[str, str, str], tuple[MapConfig, KeyframeSelector, dict[str, Any]]] = {}
        self._selector_guard = threading.Lock()
        self.quotas = TenantQuotas(repo, Limits(settings.tenant_max_maps, settings.tenant_max_keyframes,
                                                settings.tenant_max_bytes))

    # -- maps -------------------------------------------------------------------------------------
    def create_map(self, tenant: str, name: str | None, config: dict[str, Any]) -> MapRecord:
        try:
            cfg = MapConfig(**config)
        except ValidationError as e:
            raise _config_error(e) from None
        self.quotas.check_map(tenant)
        self._check_free_space()
        rec = MapRecord(map_id="m-" + uuid.uuid4().hex[:12], tenant=tenant, name=name,
                        config=cfg.model_dump(exclude_unset=False), created_at=time.time())
        self.repo.put_state(tenant, rec.map_id, MapState())
        try:
            self.repo.put_map(rec)
        except BaseException:
            self.repo.delete_map(tenant, rec.map_id)  # refused (a full disk: 507): its state.json is not left behind
            raise
        self.quotas.accepted(tenant, maps=1)
        return rec

    def list_maps(self, tenant: str, limit: int = DEFAULT_PAGE, cursor: str | None = None
                  ) -> tuple[list[MapStatus], str | None]:
        """One page of the tenant's maps, oldest first: up to ``limit`` after ``cursor`` (from the previous page).
        Returns (maps, the cursor of the next page or None at the end)."""
        recs = self.repo.list_maps(tenant)  # by created_at
        keys = [(r.created_at, r.map_id) for r in recs]
        start = 0
        if cursor:
            after = decode_cursor(cursor)
            start = next((i for i, k in enumerate(keys) if k > after), len(keys))
        page = recs[start:start + limit]
        more = start + limit < len(recs)
        nxt = encode_cursor(page[-1].created_at, page[-1].map_id) if page and more else None
        return [self.status(tenant, m.map_id) for m in page], nxt

    def status(self, tenant: str, map_id: str) -> MapStatus:
        rec = self.repo.get_map(tenant, map_id)
        st = self.repo.get_state(tenant, map_id)
        counts = {k: 0 for k in ("pending", "processing", "done", "failed")}
        for s in st.submaps.values():
            counts[s.state] += 1
        jobs = self.queue.map_jobs(tenant, map_id)
        busy = any(jobs["queued"].values()) or any(jobs["running"].values()) \
            or (tenant, map_id) in self.queue.busy_maps()
        idle = not busy and counts["pending"] == 0 and counts["processing"] == 0
        stalled = stalled_submaps(st, self.queue.outstanding(tenant, map_id)) \
            if counts["pending"] or counts["processing"] else []
        return MapStatus(
            map_id=map_id, name=rec.name, config=rec.config, created_at=rec.created_at,
            keyframes=KeyframeCounts(received=st.keyframes_received, selected=st.keyframes_selected),
            submaps=SubmapCounts(total=len(st.submaps), **counts), map_version=st.map_version,
            trajectory_version=st.trajectory_version, idle=idle, jobs=JobCounts(**jobs), last_error=st.last_error,
            stalled_submaps=stalled,
        )

    def delete_map(self, tenant: str, map_id: str) -> None:
        self.repo.get_map(tenant, map_id)
        with self.repo.map_lock(tenant, map_id):
            self.repo.delete_map(tenant, map_id)

    # -- keyframes --------------------------------------------------------------------------------
    def add_keyframe(self, tenant: str, map_id: str, keyframe_id: str, meta: KeyframeMeta, image: bytes,
                     depth: bytes | None = None, confidence: bytes | None = None) -> UploadResult:
        """Validate, stage the blobs durably (no lock), commit with the map's other pending uploads (selection,
        batching, one state write under the map lock), write meta.json, enqueue. Idempotent for identical
        content. Decision record: docs/decisions/0002-upload-path.md."""
        check_id(keyframe_id, "keyframe_id")
        config = self._map_config(tenant, map_id)
        blobs, fmt, content_hash = self._validated_blobs(meta, image, depth, confidence)
        nbytes = sum(len(b) for b in blobs.values())
        self._check_free_space()
        staged = self.repo.stage_keyframe(tenant, map_id, keyframe_id, blobs)
        up = Upload(keyframe_id, meta, blobs, fmt, content_hash, depth is not None, confidence is not None, nbytes,
                    staged)
        try:
            self._commits.submit((tenant, map_id), up, lambda: self.repo.map_lock(tenant, map_id),
                                 lambda group: self._commit_group(tenant, map_id, config, group))
        finally:
            self.repo.storage.discard_staged(staged)  # (nothing left to discard once committed)
        if up.error is not None:
            raise up.error
        if up.rec is not None and up.group is not None:
            try:
                # counted and kept in recent_keyframes until this exists: a crash before it is completed by a retry
                self.repo.put_keyframe(tenant, map_id, up.rec)
            finally:
                up.group.meta_written()
            up.group.wait()  # every keyframe of the group complete before any of its jobs can run
            if self.repo.sweep_if_deleted(tenant, map_id):  # deleted since the commit: meta.json removed again
                raise NotFoundError(f"map {map_id!r} not found")
            for j in up.jobs:
                self.queue.enqueue(j)
        assert up.out is not None
        return UploadResult(up.created, up.out)

    def _commit_group(self, tenant: str, map_id: str, config: MapConfig, group: list[Upload]) -> None:
        """Under the map lock: every upload of ``group`` checked in arrival order (re-send, conflict, quota,
        backpressure), the new ones selected and batched, their staged blobs moved into place and ONE state.json
        written that counts them all. Sets each upload's outcome; a failing store fails only the new ones and
        leaves nothing of them (their folders removed, the state not replaced)."""
        state = self.repo.get_state_for_update(tenant, map_id)
        full = self.queue.backlog(QUEUE_DEPTH_MAX_AGE_S) >= self.settings.max_queue_depth
        accepted: dict[str, Upload] = {}
        repeats: list[tuple[Upload, Upload]] = []
        new: list[Upload] = []
        for u in group:
            try:
                first = accepted.get(u.keyframe_id)
                if first is not None:  # the same id twice in one group
                    if first.content_hash != u.content_hash:
                        raise ConflictError(f"keyframe {u.keyframe_id!r} already exists with different content "
                                            f"({REPLACE_HINT})")
                    repeats.append((u, first))
                    continue
                existing = self._existing(tenant, map_id, u.keyframe_id, u.content_hash, state)
                if existing is not None:
                    u.out = existing
                    continue
                self.quotas.check_upload(tenant, u.nbytes)  # (a re-send of a stored keyframe is not refused)
                if full:
                    raise BackpressureError(retry_after=BACKPRESSURE_RETRY_S)
                self.quotas.accepted(tenant, keyframes=1, nbytes=u.nbytes)  # seen by the next upload of the group
                accepted[u.keyframe_id] = u
                new.append(u)
            except ScarfError as e:
                u.error = e
        if new:
            try:
                for u in new:
                    self._store_keyframe(tenant, map_id, config, u, state)
                self.repo.commit_keyframes(tenant, map_id, [u.staged for u in new], [u.rec for u in new if u.rec],
                                           state)
            except BaseException as e:
                # nothing half-stored: the new keyframes' folders go, the state was not replaced, no job enqueued
                self.quotas.accepted(tenant, keyframes=-len(new), nbytes=-sum(u.nbytes for u in new))
                for u in new:
                    with contextlib.suppress(OSError):
                        if u.staged.path is None:  # moved into place before the failure
                            self.repo.delete_keyframe(tenant, map_id, u.keyframe_id)
                    u.error = _store_error(e)
                    u.rec, u.out, u.jobs = None, None, []
                if not isinstance(e, Exception):
                    raise
            else:
                done = Group(len(new))
                for u in new:
                    u.group, u.created = done, True
        for u, first in repeats:
            if first.error is not None:
                u.error = _store_error(first.error)
            else:
                u.out = first.out

    def _validated_blobs(self, meta: KeyframeMeta, image: bytes, depth: bytes | None, confidence: bytes | None
                         ) -> tuple[dict[str, bytes], str, str]:
        """Every part checked before anything is stored (format, pixel limits, sizes against the camera, image
        integrity, depth and confidence decoded). Returns (blobs by name, image format, content hash)."""
        fmt = sniff_format(image)
        if fmt not in ("png", "jpeg"):
            raise UnsupportedFormatError("image must be PNG or JPEG")
        w, h = check_pixels(image, self.settings.max_image_pixels, "image")
        verify_file(image, "image")  # truncated or corrupt: refused before anything is stored
        cam = meta.camera
        if (w, h) != (cam.width, cam.height):
            raise InvalidInputError(f"image is {w}x{h} but camera says {cam.width}x{cam.height}")
        blobs = {image_blob("png" if fmt == "png" else "jpg"): image}
        if depth is not None:
            dw, dh = check_pixels(depth, self.settings.max_image_pixels, "depth")
            if (dw, dh) != (w, h):
                raise InvalidInputError(f"depth is {dw}x{dh} but image is {w}x{h}")
            decode_depth(depth, meta.depth_scale, strict=True)  # refuse bad depth before storing anything
            blobs[DEPTH_BLOB] = depth
        if confidence is not None:
            cw, ch = check_pixels(confidence, self.settings.max_image_pixels, "confidence")
            if (cw, ch) != (w, h):
                raise InvalidInputError(f"confidence is {cw}x{ch} but image is {w}x{h}")
            decode_confidence(confidence)
            blobs[CONFIDENCE_BLOB] = confidence
        hasher = hashlib.sha256(json.dumps(meta.model_dump(), sort_keys=True).encode())
        for k in sorted(blobs):
            hasher.update(k.encode())
            hasher.update(hashlib.sha256(blobs[k]).digest())
        return blobs, fmt, hasher.hexdigest()

    def _check_free_space(self) -> None:
        """507 while storage has less than ``min_free_bytes`` free: the rest is kept for processing (submaps,
        the fused map), so that a full disk never fails work already accepted."""
        if self.settings.min_free_bytes and self.repo.storage.free_bytes() < self.settings.min_free_bytes:
            raise StorageError(f"storage is nearly full (less than {self.settings.min_free_bytes} bytes free, "
                               "SCARF_MIN_FREE_BYTES, kept for processing); retry when space is freed")

    def replace_keyframe(self, tenant: str, map_id: str, keyframe_id: str, if_match: str, meta: KeyframeMeta,
                         image: bytes, depth: bytes | None = None, confidence: bytes | None = None
                         ) -> UploadResult:
        """Overwrite a stored keyframe (``If-Match``: its ETag, the quoted content hash, or ``*``) whose every
        submap has failed, or that is in no submap yet: its blobs and metadata are replaced, its selection kept,
        and its failed submaps retried (their depth predicted again). A repeat of the same replacement is a
        no-op (200). Anything else: 409 (in a submap that is not failed) or 412 (the ETag does not match)."""
        check_id(keyframe_id, "keyframe_id")
        blobs, fmt, content_hash = self._validated_blobs(meta, image, depth, confidence)
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state_for_update(tenant, map_id)
            old = self.repo.get_keyframe(tenant, map_id, keyframe_id)
            if old.content_hash == content_hash:
                return UploadResult(False, self._out(old))
            if if_match.strip() not in ("*", f'"{old.content_hash}"'):
                raise PreconditionFailedError(f"keyframe {keyframe_id!r} has ETag \"{old.content_hash}\", not "
                                              f"{if_match.strip()}")
            in_submaps = [sid for sid in state.submap_order if keyframe_id in state.submaps[sid].keyframe_ids]
            busy = [sid for sid in in_submaps if state.submaps[sid].state != "failed"]
            if busy:
                raise ConflictError(f"keyframe {keyframe_id!r} is in submap(s) {busy} that did not fail; only a "
                                    "keyframe whose submaps all failed (or that is in none) can be replaced")
            rec = old.model_copy(update={
                "timestamp": meta.timestamp, "camera": CameraRecord(**meta.camera.model_dump()),
                "position": meta.pose.position, "orientation_xyzw": meta.pose.orientation_xyzw,
                "depth_scale": meta.depth_scale, "image_ext": "png" if fmt == "png" else "jpg",
                "has_depth": depth is not None, "has_confidence": confidence is not None,
                "content_hash": content_hash, "received_at": time.time()})
            self.repo.replace_keyframe(tenant, map_id, old, rec, blobs)
            for sid in in_submaps:  # predicted from the old content: predicted again
                self.repo.storage.delete_prefix(self.repo.depth_key(tenant, map_id, sid))
            if keyframe_id in state.recent_keyframes:
                state.recent_keyframes[keyframe_id] = rec
                self.repo.put_state(tenant, map_id, state)
        retry_failed(self.repo, self.queue, tenant, map_id, in_submaps)
        return UploadResult(True, self._out(rec))

    @staticmethod
    def _out(rec: KeyframeRecord) -> KeyframeOut:
        return KeyframeOut(keyframe_id=rec.keyframe_id, selected=rec.selected, reason=rec.reason,
                           submap_id=rec.submap_ids[-1] if rec.submap_ids else None)

    def _map_config(self, tenant: str, map_id: str) -> MapConfig:
        """The map's config, validated once per map record this process has read."""
        mrec = self.repo.get_map(tenant, map_id)
        hit = self._configs.get((tenant, map_id))
        if hit is not None and hit[0] is mrec:
            return hit[1]
        config = MapConfig(**mrec.config)
        self._configs[(tenant, map_id)] = (mrec, config)
        if len(self._configs) > 1024:
            self._configs.pop(next(iter(self._configs)), None)
        return config

    def _store_keyframe(self, tenant: str, map_id: str, config: MapConfig, u: Upload, state: MapState) -> None:
        """Under the map lock: the selection and batching of one new upload applied to ``state`` (stored by the
        caller with the rest of its group); sets the upload's record, answer and jobs."""
        meta = u.meta
        rec = KeyframeRecord(
            keyframe_id=u.keyframe_id, timestamp=meta.timestamp, session=meta.session,
            camera=CameraRecord(**meta.camera.model_dump()), position=meta.pose.position,
            orientation_xyzw=meta.pose.orientation_xyzw, depth_scale=meta.depth_scale,
            image_ext="png" if u.fmt == "png" else "jpg", has_depth=u.has_depth,
            has_confidence=u.has_confidence, content_hash=u.content_hash, received_at=time.time(),
        )
        jobs: list[Job] = []
        sess = state.sessions.setdefault(meta.session, SessionState())
        key = (tenant, map_id, meta.session)
        with self._selector_guard:
            hit = self._selectors.pop(key, None)
        if hit is not None and hit[0] is config and hit[2] is sess.selector:
            selector = hit[1]  # the selector whose state_dict this session's state holds: not rebuilt
        else:
            selector = KeyframeSelector.from_state(config, sess.selector) if sess.selector else KeyframeSelector(config)
        T = pose_from_quat_t(np.asarray(rec.orientation_xyzw), np.asarray(rec.position))
        decision = selector.decide(rec.timestamp, T)
        rec.selected = decision.selected
        rec.reason = decision.reason
        submap_id = None
        if decision.selected:
            batcher = SubmapBatcher.from_state(sess.batcher) if sess.batcher \
                else SubmapBatcher(config.batch_size, config.overlap)
            batch = batcher.add(u.keyframe_id)
            sess.batcher = batcher.state_dict()
            state.keyframes_selected += 1
            if batch is not None:
                submap_id = self._new_submap(state, meta.session, batch, selector.d_max, jobs, tenant, map_id)
                rec.submap_ids.append(submap_id)
        sess.selector = selector.state_dict()
        with self._selector_guard:
            self._selectors[key] = (config, selector, sess.selector)
            if len(self._selectors) > MAX_CACHED_SELECTORS:
                self._selectors.pop(next(iter(self._selectors)))
        sess.flushed = False
        state.keyframes_received += 1
        u.rec, u.jobs = rec, jobs
        u.out = KeyframeOut(keyframe_id=u.keyframe_id, selected=rec.selected, reason=rec.reason, submap_id=submap_id)

    def _existing(self, tenant: str, map_id: str, keyframe_id: str, content_hash: str,
                  state: MapState) -> KeyframeOut | None:
        if not self.repo.keyframe_exists(tenant, map_id, keyframe_id):
            recent = state.recent_keyframes.get(keyframe_id)
            if recent is None:
                return None
            # counted in state.json but its meta.json was never written (a crash in between): complete it
            if recent.content_hash != content_hash:
                raise ConflictError(f"keyframe {keyframe_id!r} already exists with different content ({REPLACE_HINT})")
            self.repo.put_keyframe(tenant, map_id, recent)
        old = self.repo.get_keyframe(tenant, map_id, keyframe_id)
        if not self.repo.keyframe_blobs_exist(tenant, map_id, old):
            return None  # a crash left meta.json without its blobs (and uncounted): store it again
        if old.content_hash != content_hash:
            raise ConflictError(f"keyframe {keyframe_id!r} already exists with different content ({REPLACE_HINT})")
        return KeyframeOut(keyframe_id=keyframe_id, selected=old.selected, reason=old.reason,
                           submap_id=old.submap_ids[-1] if old.submap_ids else None)

    def _new_submap(self, state: MapState, session: str, batch: list[str], d_max: float, jobs: list[Job],
                    tenant: str, map_id: str) -> str:
        sid = f"sm-{state.next_submap:06d}"
        state.next_submap += 1
        state.submaps[sid] = SubmapRecord(submap_id=sid, session=session, keyframe_ids=batch,
                                          anchor_keyframe_id=batch[len(batch) // 2], d_max=d_max,
                                          queued_at=time.time())
        state.submap_order.append(sid)
        state.sessions[session].submap_ids.append(sid)
        jobs.append(new_job(DEPTH, tenant, map_id, SubmapPayload(sid)))
        return sid

    def get_keyframe(self, tenant: str, map_id: str, keyframe_id: str) -> KeyframeRecord:
        self.repo.get_map(tenant, map_id)
        return self.repo.get_keyframe(tenant, map_id, keyframe_id)

    def flush(self, tenant: str, map_id: str) -> list[str]:
        """End of a run: each session's pending partial batch becomes a submap. Returns new submap ids."""
        mrec = self.repo.get_map(tenant, map_id)
        config = MapConfig(**mrec.config)
        jobs: list[Job] = []
        new: list[str] = []
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            for name, sess in state.sessions.items():
                if not sess.batcher:
                    continue
                batcher = SubmapBatcher.from_state(sess.batcher)
                batch = batcher.flush()
                sess.batcher = batcher.state_dict()
                sess.flushed = True
                if batch:
                    selector = KeyframeSelector.from_state(config, sess.selector)
                    new.append(self._new_submap(state, name, batch, selector.d_max, jobs, tenant, map_id))
            self.repo.put_state(tenant, map_id, state)
        for j in jobs:
            self.queue.enqueue(j)
        if config.submap_scale_opt:
            self.queue.enqueue(new_job(MAP, tenant, map_id, MapPayload("all")))
        return new

    def retry_submap(self, tenant: str, map_id: str, submap_id: str) -> SubmapOut:
        """A failed submap back to `pending`, its job enqueued (409 when it has not failed)."""
        self.repo.get_map(tenant, map_id)
        rec = self.repo.get_state(tenant, map_id).submaps.get(submap_id)
        if rec is None:
            raise NotFoundError(f"submap {submap_id!r} not found")
        reset = retry_failed(self.repo, self.queue, tenant, map_id, [submap_id]) if rec.state == "failed" else []
        if not reset:
            raise ConflictError(f"submap {submap_id!r} is {rec.state}; only a failed submap can be retried")
        return self._submap_out(reset[0])

    def reconcile(self, tenant: str, map_id: str) -> dict[str, int]:
        """Reconcile one map now (lost jobs re-enqueued, transient failures retried). Returns what was done."""
        self.repo.get_map(tenant, map_id)
        counts = reconcile_map(self.repo, self.queue, tenant, map_id,
                               retry_transient=has_room(self.repo, self.settings.min_free_bytes))
        return {k: v for k, v in counts.items() if v}

    @staticmethod
    def _submap_out(rec: SubmapRecord) -> SubmapOut:
        return SubmapOut(**rec.model_dump(include=set(SubmapOut.model_fields)))

    # -- trajectory -------------------------------------------------------------------------------
    def update_trajectory(self, tenant: str, map_id: str, update: TrajectoryUpdate) -> int:
        """Apply corrected poses (all or nothing). Returns the trajectory version; repeats are no-ops."""
        self.repo.get_map(tenant, map_id)
        ids = {p.keyframe_id for p in update.poses} | {x for lc in update.loop_closures for x in (lc.a, lc.b)}
        stored = set(self.repo.list_keyframes(tenant, map_id))  # one directory listing, not one stat per pose
        unknown = sorted(k for k in ids - stored if not self.repo.keyframe_exists(tenant, map_id, k))
        if unknown:
            shown = ", ".join(unknown[:20]) + (" …" if len(unknown) > 20 else "")
            raise InvalidInputError(f"unknown keyframes ({len(unknown)}): {shown}")
        digest = hashlib.sha256(update.model_dump_json().encode()).hexdigest()
        with self.repo.map_lock(tenant, map_id):
            state = self.repo.get_state(tenant, map_id)
            # "digest:version": a repeat of the LATEST update (a client re-sending after a lost reply) is a no-op;
            # an earlier update sent again after another one is a new correction (A, B, A: version 3, poses A)
            if state.trajectory_hashes:
                last_digest, _, last_version = state.trajectory_hashes[-1].partition(":")
                if last_digest == digest and int(last_version) == state.trajectory_version:
                    return state.trajectory_version
            overrides = self.repo.get_pose_overrides(tenant, map_id)
            if update.poses:
                T = pose_from_quat_t(np.array([p.orientation_xyzw for p in update.poses]),
                                     np.array([p.position for p in update.poses]))  # (N, 4, 4), one batched call
                overrides.update(zip((p.keyframe_id for p in update.poses), T, strict=True))
            state.trajectory_version += 1
            state.map_version += 1
            state.trajectory_hashes = [*state.trajectory_hashes, f"{digest}:{state.trajectory_version}"][-256:]
            known = {(lc.a, lc.b) for lc in state.loop_closures}
            for pair in update.loop_closures:
                if (pair.a, pair.b) not in known and (pair.b, pair.a) not in known:
                    state.loop_closures.append(LoopRecord(a=pair.a, b=pair.b,
                                                          trajectory_version=state.trajectory_version))
            if update.poses:  # poses moved: loop links are re-verified with the new poses
                for rec in state.loop_closures:
                    if rec.state == "rejected":
                        rec.state = "pending"
            # the poses and the version that names them in one write: a full disk refuses both (507), never
            # stores the poses alone
            self.repo.put_state(tenant, map_id, state, along=[self.repo.pose_overrides_file(tenant, map_id, overrides)])
            version = state.trajectory_version
        self.queue.enqueue(new_job(MAP, tenant, map_id, MapPayload("all", trajectory_update=True)))
        return version

    def trajectory(self, tenant: str, map_id: str) -> list[tuple[KeyframeRecord, np.ndarray]]:
        """All keyframes with their current poses, by timestamp."""
        self.repo.get_map(tenant, map_id)
        overrides = self.repo.get_pose_overrides(tenant, map_id)
        recs = [self.repo.get_keyframe(tenant, map_id, k) for k in self.repo.list_keyframes(tenant, map_id)
                if self.repo.keyframe_exists(tenant, map_id, k)]
        recs.sort(key=lambda r: r.timestamp)
        return [(r, current_pose(r, overrides)) for r in recs]

    def trajectory_tum(self, tenant: str, map_id: str, selected_only: bool = False) -> str:
        """The current trajectory as TUM text (``io.trajectory.format_tum``), by timestamp."""
        rows = [(r, T) for r, T in self.trajectory(tenant, map_id) if r.selected or not selected_only]
        ts = np.array([r.timestamp for r, _ in rows], np.float64)
        T = np.stack([T for _, T in rows]) if rows else np.zeros((0, 4, 4))
        return format_tum(ts, T)

    # -- submaps and the fused map ----------------------------------------------------------------
    def submaps(self, tenant: str, map_id: str) -> list[SubmapOut]:
        self.repo.get_map(tenant, map_id)
        st = self.repo.get_state(tenant, map_id)
        return [self._submap_out(st.submaps[s]) for s in st.submap_order]

    def submap_ply(self, tenant: str, map_id: str, submap_id: str) -> bytes:
        self.repo.get_map(tenant, map_id)
        st = self.repo.get_state(tenant, map_id)
        rec = st.submaps.get(submap_id)
        if rec is None:
            raise NotFoundError(f"submap {submap_id!r} not found")
        if rec.state != "done":
            raise NotFoundError(f"submap {submap_id!r} is {rec.state}, no points yet")
        sm = self.reader.submap(tenant, map_id, submap_id, rec.version)
        overrides = self.repo.get_pose_overrides(tenant, map_id)
        T_now = self.reader.anchor_pose(tenant, map_id, sm, overrides)
        pts = sm.world_points(T_now, rec.scale)
        normals = estimate_normals(pts, camera_centres(sm.T_world_cam, sm.T_world_anchor, T_now, rec.scale))
        versions = {"submap_version": rec.version, "trajectory_version": st.trajectory_version}
        return ply_bytes(pts, sm.colors, sm.confidence, normals,
                         comments=map_comments(map_id, f"submap {submap_id}, scale {rec.scale:.9g}", versions))

    def fused_map(self, tenant: str, map_id: str, voxel_size: float | None = DEFAULT_VOXEL_SIZE,
                  confidence_percentile: float = DEFAULT_CONFIDENCE_PERCENTILE) -> tuple[str, int]:
        """Assemble (or reuse) the fused map for the current version. Returns (storage key, map_version)."""
        return self.fused.build(tenant, map_id, voxel_size, confidence_percentile)

    def export_map(self, tenant: str, map_id: str, fmt: ExportFormat, voxel_size: float | None = DEFAULT_VOXEL_SIZE,
                   confidence_percentile: float = DEFAULT_CONFIDENCE_PERCENTILE) -> tuple[str, int]:
        """The fused map in ``fmt`` (``fused.EXPORT_FORMATS``), built and cached when not cached. Returns
        (storage key, map_version)."""
        return self.fused.export(tenant, map_id, fmt, voxel_size, confidence_percentile)
