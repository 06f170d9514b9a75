"""The storage interface: keys are '/'-separated relative paths; every write is atomic.

Layout (per tenant and map; documented in the README):

    tenants/{tenant}/maps/{map_id}/map.json                 map record (name, config, created_at)
    tenants/{tenant}/maps/{map_id}/state.json               mapping state (selection, batching, last submaps, versions)
    tenants/{tenant}/maps/{map_id}/state-submaps/submaps-{n}-{hash}.json   the other submaps, sealed segments
    tenants/{tenant}/maps/{map_id}/keyframes/{kf}/meta.json keyframe metadata and selection decision
    tenants/{tenant}/maps/{map_id}/keyframes/{kf}/image.*   the uploaded image bytes (png / jpg)
    tenants/{tenant}/maps/{map_id}/keyframes/{kf}/depth.bin / confidence.bin   optional, as uploaded (PNG or .npy)
    tenants/{tenant}/maps/{map_id}/keyframes/.tmp-stage-{kf}-*/ an upload's blobs before its group commit
    tenants/{tenant}/maps/{map_id}/depth/{sid}.npz          a DEPTH job's prediction, until the SUBMAP job used it
    tenants/{tenant}/maps/{map_id}/submaps/{sid}.npz        a built submap (named arrays + JSON metadata)
    tenants/{tenant}/maps/{map_id}/links/loop-{a}-{b}.npz   a verified loop link's correspondences
    tenants/{tenant}/maps/{map_id}/trajectory.npz           applied trajectory updates (ids, 4x4 poses)
    tenants/{tenant}/maps/{map_id}/jobs/map-applied.json    the map version the last map job left
    tenants/{tenant}/maps/{map_id}/cache/map-{key}.ply      fused-map cache per version and parameters
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Staged:
    """Files prepared by ``Storage.stage`` for the folder ``key``, not visible until ``commit_staged``.
    ``path``: where a backend keeps them meanwhile (None: ``files`` are held in memory)."""

    key: str
    files: dict[str, bytes] = field(default_factory=dict)
    path: str | None = None


class Storage(ABC):
    """Blob storage with atomic puts. Implementations: ``LocalStorage`` (data directory)."""

    @abstractmethod
    def put_bytes(self, key: str, data: bytes) -> None:
        """Store ``data`` under ``key`` atomically (readers see the old or the new value, never half)."""

    def put_many(self, items: list[tuple[str, bytes]]) -> None:
        """Store several values, each atomically, made visible in the given order (a crash leaves a prefix of
        them visible). Backends may overlap the writes; this default stores them one after the other."""
        for key, data in items:
            self.put_bytes(key, data)

    def stage(self, key: str, files: dict[str, bytes]) -> Staged:
        """Make ``files`` (name -> bytes) durable for the folder ``key`` without making them visible (no lock
        needed: the staging place is private to the caller). This default keeps them in memory."""
        return Staged(key, dict(files))

    def commit_staged(self, staged: list[Staged]) -> None:
        """Each staged folder replaces whatever is at its ``key`` (its files and nothing else), durably, before
        this returns; the caller holds the lock that makes these keys its own. This default writes the files."""
        for st in staged:
            self.delete_prefix(st.key)
            self.put_many([(f"{st.key}/{name}", data) for name, data in st.files.items()])

    def discard_staged(self, staged: Staged) -> None:
        """Forget a staged folder that was not committed (no error when it is gone)."""
        staged.files.clear()

    @abstractmethod
    def get_bytes(self, key: str) -> bytes:
        """Raise FileNotFoundError when missing."""

    @abstractmethod
    def exists(self, key: str) -> bool: ...

    @abstractmethod
    def list(self, prefix: str) -> list[str]:
        """Immediate children names under ``prefix`` (files and folders), sorted."""

    @abstractmethod
    def delete_prefix(self, prefix: str) -> None:
        """Delete ``prefix`` and everything below it (no error when missing)."""

    @abstractmethod
    def local_path(self, key: str) -> Path | None:
        """A filesystem path for ``key`` when the backend has one (for zero-copy file responses)."""

    @abstractmethod
    def lock(self, key: str) -> Any:
        """A context manager holding an exclusive lock named ``key`` (across processes sharing storage)."""

    @abstractmethod
    def sweep_leftovers(self, max_age_s: float) -> int:
        """Remove what interrupted writes and deletes left behind (temp files, half-deleted trees) older than
        ``max_age_s`` seconds (younger ones may belong to a write in progress in another process). Returns how
        many were removed."""

    @abstractmethod
    def free_bytes(self) -> int:
        """Bytes free for new data (the filesystem's space available to this process)."""

    def put_json(self, key: str, obj: Any) -> None:
        self.put_bytes(key, json.dumps(obj, separators=(",", ":"), sort_keys=True).encode())

    def get_json(self, key: str) -> Any:
        return json.loads(self.get_bytes(key))

    def iter_keys(self, prefix: str) -> Iterator[str]:
        for name in self.list(prefix):
            yield f"{prefix.rstrip('/')}/{name}"
