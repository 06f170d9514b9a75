"""Maps, keyframes, submaps and job results on top of a ``Storage`` (layout in ``storage.base``)."""

from __future__ import annotations

import hashlib
import io
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import TypeAdapter

from scarf_service.errors import NotFoundError, StorageError
from scarf_service.storage.base import Staged, Storage
from scarf_service.storage.records import KeyframeRecord, MapRecord, MapState, SubmapRecord

#: accepted keyframes kept in ``MapState.recent_keyframes`` (more while some of them have no meta.json yet)
RECENT_KEYFRAMES = 8
#: a counted keyframe without meta.json this long after it was received lost its upload (a crash between the
#: state and its meta.json, never retried): a later commit writes its meta.json from ``recent_keyframes``
ORPHAN_S = 60.0
PARSED_CACHE = 256  # maps whose last parsed map.json / written state.json this process keeps
DEPTH_BLOB = "depth.bin"  # a keyframe's uploaded depth as sent (16-bit PNG or float32 .npy)
CONFIDENCE_BLOB = "confidence.bin"  # a keyframe's uploaded confidence as sent (8/16-bit PNG or float32 .npy)
#: submap records per sealed segment of the map state: ``state.json`` keeps fewer than this many submaps inline
SEGMENT_SUBMAPS = 32
SEGMENT_DIR = "state-submaps"  # beside state.json: ``submaps-{index}-{content hash}.json``, never changed in place
STATE_READ_TRIES = 20  # a reader that finds a segment gone (replaced by a writer meanwhile) reads state.json again
_SEGMENT = TypeAdapter(list[SubmapRecord])


@dataclass(frozen=True)
class Segment:
    """A sealed segment of a map state: its file name, its submap ids in order, and those ids by session."""

    name: str
    ids: tuple[str, ...]
    by_session: dict[str, list[str]]

    @staticmethod
    def of(name: str, records: list[SubmapRecord]) -> Segment:
        by_session: dict[str, list[str]] = {}
        for r in records:
            by_session.setdefault(r.session, []).append(r.submap_id)
        return Segment(name, tuple(r.submap_id for r in records), by_session)


@dataclass(frozen=True)
class _Assembled:
    """The sealed part of a map state as this process last read or wrote it (never handed out: copied)."""

    segments: list[Segment]
    submaps: dict[str, SubmapRecord]
    order: list[str]
    by_session: dict[str, list[str]]


def _by_session(sealed: list[Segment]) -> dict[str, list[str]]:
    """Every session's submap ids in the sealed segments, in order."""
    out: dict[str, list[str]] = {}
    for seg in sealed:
        for name, ids in seg.by_session.items():
            out.setdefault(name, []).extend(ids)
    return out


def _strippable(state: MapState, segments: list[Segment], counts: dict[str, int | None]) -> dict[str, int | None]:
    """``counts`` (per session: how many of its first ``submap_ids`` earlier segments hold) carried over
    ``segments``: a session's ids in a segment must be the next ones of its ``submap_ids`` (None otherwise)."""
    for seg in segments:
        for name, ids in seg.by_session.items():
            c = counts.get(name, 0)
            if c is None:
                continue
            sess = state.sessions.get(name)
            counts[name] = c + len(ids) if sess is not None and sess.submap_ids[c:c + len(ids)] == ids else None
    return counts


FEATURES_PREFIX = "features-"  # a keyframe's extracted image features, one blob per feature signature


def features_blob(signature: str) -> str:
    """The blob name of a keyframe's features for ``signature`` (matcher settings and processing grid)."""
    return f"{FEATURES_PREFIX}{hashlib.sha256(signature.encode()).hexdigest()[:16]}.npz"


def image_blob(ext: str) -> str:
    """The blob name of a keyframe's image (``ext``: png | jpg)."""
    return f"image.{ext}"


def keyframe_blob_names(rec: KeyframeRecord) -> list[str]:
    """Every blob a complete keyframe has: its image, then depth and confidence when uploaded."""
    return [image_blob(rec.image_ext)] + [DEPTH_BLOB] * rec.has_depth + [CONFIDENCE_BLOB] * rec.has_confidence


def _map_prefix(tenant: str, map_id: str) -> str:
    return f"tenants/{tenant}/maps/{map_id}"


class MapRepository:
    """Typed access to one storage; all ids are validated by the caller (HTTP layer) before they get here."""

    def __init__(self, storage: Storage) -> None:
        self.storage = storage
        # parsed records keyed by the exact bytes they were parsed from: a file that changed (another process,
        # a job) no longer matches and is parsed again
        self._maps: OrderedDict[tuple[str, str], tuple[bytes, MapRecord]] = OrderedDict()
        self._states: OrderedDict[tuple[str, str], tuple[bytes, MapState]] = OrderedDict()
        # the upload path's sealed segments per map, as last read or written (a segment never changes in place)
        self._assembled: OrderedDict[tuple[str, str], _Assembled] = OrderedDict()
        self._cache_guard = threading.Lock()

    def _remember(self, cache: OrderedDict[tuple[str, str], Any], key: tuple[str, str], value: Any) -> None:
        with self._cache_guard:
            cache[key] = value
            cache.move_to_end(key)
            while len(cache) > PARSED_CACHE:
                cache.popitem(last=False)

    # -- maps -------------------------------------------------------------------------------------
    def map_prefix(self, tenant: str, map_id: str) -> str:
        return _map_prefix(tenant, map_id)

    def put_map(self, rec: MapRecord) -> None:
        self.storage.put_bytes(f"{_map_prefix(rec.tenant, rec.map_id)}/map.json", rec.model_dump_json().encode())

    def get_map(self, tenant: str, map_id: str) -> MapRecord:
        """The map record (shared between callers: do not modify it)."""
        try:
            raw = self.storage.get_bytes(f"{_map_prefix(tenant, map_id)}/map.json")
        except FileNotFoundError:
            raise NotFoundError(f"map {map_id!r} not found") from None
        hit = self._maps.get((tenant, map_id))
        if hit is not None and hit[0] == raw:
            return hit[1]
        rec = MapRecord.model_validate_json(raw)
        self._remember(self._maps, (tenant, map_id), (raw, rec))
        return rec

    def map_exists(self, tenant: str, map_id: str) -> bool:
        return self.storage.exists(f"{_map_prefix(tenant, map_id)}/map.json")

    def list_maps(self, tenant: str) -> list[MapRecord]:
        out = []
        for mid in self.storage.list(f"tenants/{tenant}/maps"):
            try:
                out.append(self.get_map(tenant, mid))
            except NotFoundError:
                continue
        return sorted(out, key=lambda r: r.created_at)

    def list_tenants(self) -> list[str]:
        return self.storage.list("tenants")

    def delete_map(self, tenant: str, map_id: str) -> None:
        self.storage.delete_prefix(_map_prefix(tenant, map_id))

    def sweep_if_deleted(self, tenant: str, map_id: str) -> bool:
        """Remove what a job or an upload that ran across the map's DELETE wrote after it (its submap, features, a
        keyframe's meta.json), so that nothing of a deleted map stays on disk. True when the map is gone."""
        if self.map_exists(tenant, map_id):
            return False
        with self.map_lock(tenant, map_id):
            if not self.map_exists(tenant, map_id):
                self.delete_map(tenant, map_id)
                return True
        return False

    @contextmanager
    def map_lock(self, tenant: str, map_id: str) -> Iterator[None]:
        with self.storage.lock(f"{tenant}/{map_id}"):
            yield

    def get_state(self, tenant: str, map_id: str) -> MapState:
        """The map's state, parsed from storage (the caller may change and store it)."""
        return self._read_state(tenant, map_id, shared=False)[1]

    def get_state_for_update(self, tenant: str, map_id: str) -> MapState:
        """Under the map lock, for the upload path (:meth:`commit_keyframes`): when state.json holds exactly what
        this process's last store wrote, that object is returned (no parsing); otherwise only state.json and the
        segments this process has not parsed yet are parsed. The sealed submap records are shared with this
        process's cache: the caller may add submaps and change everything else, never an existing submap."""
        return self._read_state(tenant, map_id, shared=True)[1]

    def _read_state(self, tenant: str, map_id: str, shared: bool) -> tuple[bytes, MapState]:
        """(state.json's bytes, the full state): its inline submaps after those of its sealed segments. A segment
        that a writer replaced between the two reads sends the reader back to state.json."""
        key = (tenant, map_id)
        for _ in range(STATE_READ_TRIES):
            try:
                raw = self.storage.get_bytes(f"{_map_prefix(tenant, map_id)}/state.json")
            except FileNotFoundError:
                return b"", MapState()
            if shared:
                with self._cache_guard:
                    hit = self._states.pop(key, None)  # the caller owns the object now
                if hit is not None and hit[0] == raw:
                    return raw, hit[1]
            state = MapState.model_validate_json(raw)
            if not state.submap_segments:  # a small map, or a data directory of before the segments
                return raw, state
            try:
                return raw, self._with_segments(tenant, map_id, state, shared)
            except FileNotFoundError:
                continue
        raise StorageError(f"the state of map {map_id!r} keeps changing under this reader; try again")

    def _with_segments(self, tenant: str, map_id: str, state: MapState, shared: bool) -> MapState:
        """``state`` (parsed from state.json) completed with the submaps of its sealed segments. ``shared``: segments
        this process assembled before for this map are taken from its cache, only the newer ones are read."""
        key = (tenant, map_id)
        with self._cache_guard:
            prev = self._assembled.get(key) if shared else None
        names = state.submap_segments
        if prev is not None and len(prev.segments) <= len(names) and \
                all(seg.name == n for seg, n in zip(prev.segments, names, strict=False)):
            sealed, submaps = list(prev.segments), dict(prev.submaps)
            order, by_session = list(prev.order), dict(prev.by_session)
        else:
            sealed, submaps, order, by_session = [], {}, [], {}
        for name in names[len(sealed):]:
            recs = _SEGMENT.validate_json(self.storage.get_bytes(f"{self._segment_prefix(tenant, map_id)}/{name}"))
            seg = Segment.of(name, recs)
            sealed.append(seg)
            for r in recs:
                submaps[r.submap_id] = r
            order.extend(seg.ids)
            for sess_name, ids in seg.by_session.items():
                by_session[sess_name] = by_session.get(sess_name, []) + ids
        if shared:
            self._remember(self._assembled, key, _Assembled(list(sealed), dict(submaps), list(order), by_session))
        stripped: dict[str, int | None] = {}
        for name, sess in state.sessions.items():
            mine = by_session.get(name)
            k = sess.sealed_submap_ids
            if k:
                sess.submap_ids = (mine or [])[:k] + sess.submap_ids
                sess.sealed_submap_ids = 0
            if mine:
                stripped[name] = len(mine) if k == len(mine) or sess.submap_ids[:len(mine)] == mine else None
        state.submap_order = order + state.submap_order
        submaps.update(state.submaps)
        state.submaps = submaps
        state._sealed = sealed
        state._stripped = stripped
        return state

    def _segment_prefix(self, tenant: str, map_id: str) -> str:
        return f"{_map_prefix(tenant, map_id)}/{SEGMENT_DIR}"

    def put_state(self, tenant: str, map_id: str, state: MapState,
                  along: Sequence[tuple[str, bytes]] = ()) -> None:
        """Store the state (under the map lock, except for a new map): the sealed segments whose content changed,
        then state.json. Every sealed segment is serialized to find out which changed. ``along``: other files
        (key, bytes) of the same change, written in the same ``put_many`` (e.g. ``pose_overrides_file``): a full
        disk stores all of them or none."""
        self._store_state(tenant, map_id, state, trust_sealed=False, along=along)

    def _store_state(self, tenant: str, map_id: str, state: MapState, trust_sealed: bool,
                     along: Sequence[tuple[str, bytes]] = ()) -> bytes:
        """Write ``state``: its submaps in ``submap_order`` cut into sealed segments of ``SEGMENT_SUBMAPS`` (content-
        named files, new ones written first) and a tail kept inline in state.json, written last (atomic: a crash
        leaves the old state.json and its segments, or the new ones). ``trust_sealed``: a segment with the same
        ids as when read is unchanged (the upload path never changes an existing submap) and is not serialized.
        Segments no longer named are removed (readers that still wanted one read state.json again).
        Returns state.json's bytes."""
        order = state.submap_order
        n_sealed = len(order) // SEGMENT_SUBMAPS
        known: list[Segment] = state._sealed
        old_names = {seg.name for seg in known}
        sealed: list[Segment] = []
        files: list[tuple[str, bytes]] = []
        segs = self._segment_prefix(tenant, map_id)
        kept = 0  # leading segments known to be unchanged
        for i in range(n_sealed):
            lo, hi = i * SEGMENT_SUBMAPS, (i + 1) * SEGMENT_SUBMAPS
            # the upload path only appends: a segment that starts and ends with the ids it had is the same
            if trust_sealed and i == kept < len(known) and known[i].ids[0] == order[lo] \
                    and known[i].ids[-1] == order[hi - 1]:
                sealed.append(known[i])
                kept += 1
                continue
            recs = [state.submaps[sid] for sid in order[lo:hi]]
            raw_seg = _SEGMENT.dump_json(recs)
            name = f"submaps-{i:06d}-{hashlib.sha256(raw_seg).hexdigest()[:16]}.json"
            if name not in old_names:
                files.append((f"{segs}/{name}", raw_seg))
            sealed.append(Segment.of(name, recs))
        tail = order[n_sealed * SEGMENT_SUBMAPS:]
        inline = {sid: state.submaps[sid] for sid in tail}
        if len(state.submaps) != len(order):  # records outside submap_order (not made by the service): kept inline
            listed = set(order)
            inline.update((sid, rec) for sid, rec in state.submaps.items() if sid not in listed)
        # each session's ids that the segments hold are left out on disk, where the read re-derives exactly them
        if kept == len(known):
            stripped = _strippable(state, sealed[kept:], dict(state._stripped))
        else:
            stripped = _strippable(state, sealed, {})
        sessions = {}
        for name, sess in state.sessions.items():
            k = stripped.get(name)
            if k:
                sess = sess.model_copy(update={"submap_ids": sess.submap_ids[k:], "sealed_submap_ids": k})
            sessions[name] = sess
        head = state.model_copy(update={"submaps": inline, "submap_order": tail,
                                        "submap_segments": [seg.name for seg in sealed], "sessions": sessions})
        raw = head.model_dump_json().encode()
        self.storage.put_many([*along, *files, (f"{_map_prefix(tenant, map_id)}/state.json", raw)])
        state.submap_segments = head.submap_segments
        state._sealed = sealed
        state._stripped = stripped
        names = {seg.name for seg in sealed}
        if files or not old_names <= names:  # something was replaced (or a crash may have left a segment behind)
            for name in self.storage.list(segs):
                if name not in names:
                    self.storage.delete_prefix(f"{segs}/{name}")
        return raw

    # -- keyframes --------------------------------------------------------------------------------
    def _kf(self, tenant: str, map_id: str, kf: str) -> str:
        return f"{_map_prefix(tenant, map_id)}/keyframes/{kf}"

    def get_keyframe(self, tenant: str, map_id: str, kf: str) -> KeyframeRecord:
        try:
            raw = self.storage.get_bytes(f"{self._kf(tenant, map_id, kf)}/meta.json")
            return KeyframeRecord.model_validate_json(raw)
        except FileNotFoundError:
            raise NotFoundError(f"keyframe {kf!r} not found in map {map_id!r}") from None

    def keyframe_exists(self, tenant: str, map_id: str, kf: str) -> bool:
        return self.storage.exists(f"{self._kf(tenant, map_id, kf)}/meta.json")

    def keyframe_blobs_exist(self, tenant: str, map_id: str, rec: KeyframeRecord) -> bool:
        """Whether every blob of the keyframe is stored (a crash may leave meta.json without them)."""
        return all(self.storage.exists(f"{self._kf(tenant, map_id, rec.keyframe_id)}/{b}")
                   for b in keyframe_blob_names(rec))

    def delete_keyframe(self, tenant: str, map_id: str, kf: str) -> None:
        """The keyframe's folder and everything in it (no error when missing)."""
        self.storage.delete_prefix(self._kf(tenant, map_id, kf))

    def put_keyframe_blobs(self, tenant: str, map_id: str, kf: str, blobs: dict[str, bytes]) -> None:
        """Blobs first (``image.png``, ``depth.bin``, ...); the meta.json written last marks the keyframe complete."""
        for name, data in blobs.items():
            self.storage.put_bytes(f"{self._kf(tenant, map_id, kf)}/{name}", data)

    def put_keyframe(self, tenant: str, map_id: str, rec: KeyframeRecord) -> None:
        self.storage.put_bytes(f"{self._kf(tenant, map_id, rec.keyframe_id)}/meta.json", rec.model_dump_json().encode())

    def put_keyframe_with_state(self, tenant: str, map_id: str, rec: KeyframeRecord, blobs: dict[str, bytes],
                                state: MapState) -> None:
        """A new keyframe in one go, made visible in this order: its blobs, then the map state that counts it
        (and keeps ``rec`` in ``recent_keyframes``), then meta.json, which marks it complete. A crash before the
        state leaves uncounted blobs (the retry stores them again); a crash after it is completed from
        ``recent_keyframes`` by the retry. (The upload path itself commits groups: ``commit_keyframes``.)"""
        staged = self.stage_keyframe(tenant, map_id, rec.keyframe_id, blobs)
        try:
            self.commit_keyframes(tenant, map_id, [staged], [rec], state)
        finally:
            self.storage.discard_staged(staged)
        self.put_keyframe(tenant, map_id, rec)

    def stage_keyframe(self, tenant: str, map_id: str, kf: str, blobs: dict[str, bytes]) -> Staged:
        """The keyframe's blobs made durable out of sight (no lock needed; ``commit_keyframes`` shows them)."""
        return self.storage.stage(self._kf(tenant, map_id, kf), blobs)

    def commit_keyframes(self, tenant: str, map_id: str, staged: list[Staged], recs: list[KeyframeRecord],
                         state: MapState) -> None:
        """Under the map lock, a group of new keyframes: their staged blobs moved into place (durable), then ONE
        state.json that counts them all and keeps their records in ``recent_keyframes``. Their meta.json files
        (``put_keyframe``) follow, outside the lock; until a keyframe's meta.json exists its record stays in
        ``recent_keyframes``, so that a retry after a crash completes it rather than counting it again."""
        if staged:
            self.storage.commit_staged(staged)
        for rec in recs:
            state.recent_keyframes[rec.keyframe_id] = rec
        fresh = {r.keyframe_id for r in recs}
        for kf in list(state.recent_keyframes):
            if len(state.recent_keyframes) <= max(RECENT_KEYFRAMES, len(fresh)):
                break
            if kf in fresh:
                continue
            rec = state.recent_keyframes[kf]
            if self.keyframe_exists(tenant, map_id, kf):  # complete: no longer needed for a retry
                state.recent_keyframes.pop(kf)
            elif time.time() - rec.received_at > ORPHAN_S:  # its upload died after the state: completed here
                self.put_keyframe(tenant, map_id, rec)
                state.recent_keyframes.pop(kf)
        raw = self._store_state(tenant, map_id, state, trust_sealed=True)
        self._remember(self._states, (tenant, map_id), (raw, state))
        if state.submap_segments:  # what the next group of this process needs not read again
            key = (tenant, map_id)
            with self._cache_guard:
                prev = self._assembled.get(key)
            sealed: list[Segment] = state._sealed
            if prev is not None and len(prev.segments) == len(sealed) and prev.segments[-1] is sealed[-1]:
                return  # (the segments of the last group)
            if prev is None or len(prev.segments) > len(sealed) or \
                    any(a is not b for a, b in zip(prev.segments, sealed, strict=False)):
                prev = _Assembled([], {}, [], {})
            submaps, order, by_session = dict(prev.submaps), list(prev.order), dict(prev.by_session)
            for seg in sealed[len(prev.segments):]:
                submaps.update((sid, state.submaps[sid]) for sid in seg.ids)
                order.extend(seg.ids)
                for sess_name, ids in seg.by_session.items():
                    by_session[sess_name] = by_session.get(sess_name, []) + ids
            self._remember(self._assembled, key, _Assembled(list(sealed), submaps, order, by_session))

    def replace_keyframe(self, tenant: str, map_id: str, old: KeyframeRecord, rec: KeyframeRecord,
                         blobs: dict[str, bytes]) -> None:
        """Overwrite a stored keyframe: the new blobs, then its meta.json (visible in that order), then the old
        blobs the new record no longer has (an image of the other format, a dropped depth or confidence). An
        interrupted replacement leaves the old meta.json: sending the replacement again completes it."""
        kf = self._kf(tenant, map_id, rec.keyframe_id)
        self.storage.put_many([*((f"{kf}/{name}", data) for name, data in blobs.items()),
                               (f"{kf}/meta.json", rec.model_dump_json().encode())])
        for name in set(keyframe_blob_names(old)) - set(blobs):
            self.storage.delete_prefix(f"{kf}/{name}")
        for name in self.storage.list(kf):  # features of the old image
            if name.startswith(FEATURES_PREFIX):
                self.storage.delete_prefix(f"{kf}/{name}")

    def get_keyframe_blob(self, tenant: str, map_id: str, kf: str, name: str) -> bytes:
        return self.storage.get_bytes(f"{self._kf(tenant, map_id, kf)}/{name}")

    def list_keyframes(self, tenant: str, map_id: str) -> list[str]:
        return self.storage.list(f"{_map_prefix(tenant, map_id)}/keyframes")

    # -- trajectory -------------------------------------------------------------------------------
    def get_pose_overrides(self, tenant: str, map_id: str) -> dict[str, np.ndarray]:
        """keyframe id -> (4, 4) T_world_cam from applied trajectory updates (``trajectory.npz``)."""
        try:
            z = np.load(io.BytesIO(self.storage.get_bytes(f"{_map_prefix(tenant, map_id)}/trajectory.npz")))
        except FileNotFoundError:
            return {}
        return dict(zip(z["ids"].tolist(), z["T"], strict=True))

    def put_pose_overrides(self, tenant: str, map_id: str, poses: dict[str, np.ndarray]) -> None:
        self.storage.put_bytes(*self.pose_overrides_file(tenant, map_id, poses))

    def pose_overrides_file(self, tenant: str, map_id: str, poses: dict[str, np.ndarray]) -> tuple[str, bytes]:
        """``trajectory.npz`` (key, bytes) for ``poses``: keyframe id -> (4, 4) T_world_cam."""
        buf = io.BytesIO()
        ids = list(poses)
        T = np.stack([np.asarray(poses[k], np.float64).reshape(4, 4) for k in ids]) if ids else np.zeros((0, 4, 4))
        np.savez(buf, ids=np.array(ids, dtype=str), T=T)
        return f"{_map_prefix(tenant, map_id)}/trajectory.npz", buf.getvalue()

    # -- submaps ----------------------------------------------------------------------------------
    def put_submap(self, tenant: str, map_id: str, submap_id: str, arrays: dict[str, np.ndarray],
                   meta: dict[str, Any]) -> None:
        """A built submap as named arrays plus JSON metadata (``submaps/{sid}.npz``; the job layer's
        ``jobs.submaps`` converts it from and to the engine's ``Submap``)."""
        buf = io.BytesIO()
        npz: dict[str, Any] = {**arrays, "meta": np.frombuffer(json.dumps(meta, default=float).encode(), np.uint8)}
        np.savez(buf, **npz)
        self.storage.put_bytes(f"{_map_prefix(tenant, map_id)}/submaps/{submap_id}.npz", buf.getvalue())

    def get_submap(self, tenant: str, map_id: str, submap_id: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The arrays and metadata ``put_submap`` stored."""
        try:
            raw = self.storage.get_bytes(f"{_map_prefix(tenant, map_id)}/submaps/{submap_id}.npz")
        except FileNotFoundError:
            raise NotFoundError(f"submap {submap_id!r} has no data yet") from None
        z = np.load(io.BytesIO(raw))
        meta = json.loads(z["meta"].tobytes())
        return {k: z[k] for k in z.files if k != "meta"}, meta

    # -- keyframe features ------------------------------------------------------------------------
    def put_keyframe_features(self, tenant: str, map_id: str, kf: str, signature: str,
                              arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        """A keyframe's extracted features as named arrays plus JSON metadata
        (``keyframes/{kf}/features-{hash of signature}.npz``; the job layer's ``jobs.features`` converts)."""
        buf = io.BytesIO()
        npz: dict[str, Any] = {**arrays, "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
        np.savez(buf, **npz)
        self.storage.put_bytes(f"{self._kf(tenant, map_id, kf)}/{features_blob(signature)}", buf.getvalue())

    def get_keyframe_features(self, tenant: str, map_id: str, kf: str, signature: str
                              ) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
        """The stored features of ``signature`` (arrays, metadata), None when there are none."""
        try:
            raw = self.storage.get_bytes(f"{self._kf(tenant, map_id, kf)}/{features_blob(signature)}")
        except FileNotFoundError:
            return None
        z = np.load(io.BytesIO(raw))
        return {k: z[k] for k in z.files if k != "meta"}, json.loads(z["meta"].tobytes())

    # -- loop links -------------------------------------------------------------------------------
    def put_link(self, tenant: str, map_id: str, name: str, a: str, b: str, p_a: np.ndarray, p_b: np.ndarray,
                 info: dict[str, Any]) -> None:
        """A loop link: (M, 3) float32 anchor-frame points in submaps ``a`` and ``b``."""
        buf = io.BytesIO()
        np.savez(buf, p_a=p_a.astype(np.float32), p_b=p_b.astype(np.float32),
                 meta=np.frombuffer(json.dumps({"a": a, "b": b, "info": info}, default=str).encode(), np.uint8))
        self.storage.put_bytes(f"{_map_prefix(tenant, map_id)}/links/{name}.npz", buf.getvalue())

    def get_link(self, tenant: str, map_id: str, name: str) -> tuple[str, str, np.ndarray, np.ndarray, dict[str, Any]]:
        z = np.load(io.BytesIO(self.storage.get_bytes(f"{_map_prefix(tenant, map_id)}/links/{name}.npz")))
        meta = json.loads(z["meta"].tobytes())
        return meta["a"], meta["b"], z["p_a"], z["p_b"], meta["info"]

    # -- job results ------------------------------------------------------------------------------
    def depth_key(self, tenant: str, map_id: str, submap_id: str) -> str:
        """Where a DEPTH job leaves its prediction for the SUBMAP job (deleted once the submap is done)."""
        return f"{_map_prefix(tenant, map_id)}/depth/{submap_id}.npz"

    def map_applied_key(self, tenant: str, map_id: str) -> str:
        """The map version the last map-level job left (read by the reconciliation pass)."""
        return f"{_map_prefix(tenant, map_id)}/jobs/map-applied.json"

    # -- fused-map cache --------------------------------------------------------------------------
    def cache_key(self, tenant: str, map_id: str, name: str) -> str:
        return f"{_map_prefix(tenant, map_id)}/cache/{name}"

    def cached_files(self, tenant: str, map_id: str) -> list[str]:
        """Names of the map's cached files (``cache_key(tenant, map_id, name)`` is each one's key)."""
        return self.storage.list(self.cache_key(tenant, map_id, "").rstrip("/"))

    def replace_cache(self, tenant: str, map_id: str, key: str, data: bytes) -> None:
        """Store ``data`` at ``key`` (a ``cache_key``) as the map's only cached file (one version at a time)."""
        for old in self.cached_files(tenant, map_id):
            self.storage.delete_prefix(self.cache_key(tenant, map_id, old))
        self.storage.put_bytes(key, data)
