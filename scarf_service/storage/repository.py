"""Maps, keyframes, submaps and job results on top of a ``Storage`` (layout in ``storage.base``)."""

from __future__ import annotations

import hashlib
import io
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from scarf_service.errors import NotFoundError
from scarf_service.storage.base import Staged, Storage
from scarf_service.storage.records import KeyframeRecord, MapRecord, MapState

#: accepted keyframes kept in ``MapState.recent_keyframes`` (more while some of them have no meta.json yet)
RECENT_KEYFRAMES = 8
#: a counted keyframe without meta.json this long after it was received lost its upload (a crash between the
#: state and its meta.json, never retried): a later commit writes its meta.json from ``recent_keyframes``
ORPHAN_S = 60.0
PARSED_CACHE = 256  # maps whose last parsed map.json / written state.json this process keeps
DEPTH_BLOB = "depth.bin"  # a keyframe's uploaded depth as sent (16-bit PNG or float32 .npy)
CONFIDENCE_BLOB = "confidence.bin"  # a keyframe's uploaded confidence as sent (8/16-bit PNG or float32 .npy)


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

    @contextmanager
    def map_lock(self, tenant: str, map_id: str) -> Iterator[None]:
        with self.storage.lock(f"{tenant}/{map_id}"):
            yield

    def get_state(self, tenant: str, map_id: str) -> MapState:
        try:
            return MapState.model_validate_json(self.storage.get_bytes(f"{_map_prefix(tenant, map_id)}/state.json"))
        except FileNotFoundError:
            return MapState()

    def get_state_for_update(self, tenant: str, map_id: str) -> MapState:
        """Under the map lock: the state to change and store with :meth:`put_keyframe_with_state`. When the file
        holds exactly what this process's last such store wrote, that object is returned (no parsing)."""
        try:
            raw = self.storage.get_bytes(f"{_map_prefix(tenant, map_id)}/state.json")
        except FileNotFoundError:
            return MapState()
        with self._cache_guard:
            hit = self._states.pop((tenant, map_id), None)  # the caller owns the object now
        if hit is not None and hit[0] == raw:
            return hit[1]
        return MapState.model_validate_json(raw)

    def put_state(self, tenant: str, map_id: str, state: MapState) -> None:
        self.storage.put_bytes(f"{_map_prefix(tenant, map_id)}/state.json", state.model_dump_json().encode())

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
        raw = state.model_dump_json().encode()
        self.storage.put_bytes(f"{_map_prefix(tenant, map_id)}/state.json", raw)
        self._remember(self._states, (tenant, map_id), (raw, state))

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
        buf = io.BytesIO()
        ids = list(poses)
        T = np.stack([np.asarray(poses[k], np.float64).reshape(4, 4) for k in ids]) if ids else np.zeros((0, 4, 4))
        np.savez(buf, ids=np.array(ids, dtype=str), T=T)
        self.storage.put_bytes(f"{_map_prefix(tenant, map_id)}/trajectory.npz", buf.getvalue())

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
