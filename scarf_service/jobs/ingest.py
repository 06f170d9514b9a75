"""Group commit of keyframe uploads (decision record: docs/decisions/0002-upload-path.md).

Uploads of one map are committed in groups: an upload whose blobs are staged joins its map's pending list;
the first one that finds no committer running becomes the group's leader, takes the map lock (which orders
groups of several processes), takes every upload pending by then and commits them all with one state write.
Uploads that arrive meanwhile wait for the next group, whose leader is the first of them."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from scarf_service.jobs.queue import Job
from scarf_service.metrics import UPLOAD_GROUP_SIZE
from scarf_service.schemas import KeyframeMeta, KeyframeOut
from scarf_service.storage.base import Staged
from scarf_service.storage.records import KeyframeRecord

MAX_GROUP = 256  # uploads committed together at most (the rest wait for the next group)


@dataclass(eq=False)
class Upload:
    """One upload on its way through a group commit; ``commit`` fills in the outcome."""

    keyframe_id: str
    meta: KeyframeMeta
    blobs: dict[str, bytes]
    fmt: str
    content_hash: str
    has_depth: bool
    has_confidence: bool
    nbytes: int
    staged: Staged
    created: bool = False
    out: KeyframeOut | None = None
    error: BaseException | None = None
    rec: KeyframeRecord | None = None  # set when this upload stored a new keyframe (its meta.json is written next)
    jobs: list[Job] = field(default_factory=list)
    group: Group | None = None
    _done: threading.Event = field(default_factory=threading.Event)
    _lead: bool = False


class Group:
    """The new keyframes of one committed group: each writes its meta.json, and the group's jobs are enqueued
    only once every meta.json of the group is there (a submap job may read any keyframe of its batch)."""

    def __init__(self, new: int) -> None:
        self._left = new
        self._guard = threading.Lock()
        self._complete = threading.Event()
        if new == 0:
            self._complete.set()

    def meta_written(self) -> None:
        """This member's meta.json is written (or failed): one fewer to wait for."""
        with self._guard:
            self._left -= 1
            if self._left <= 0:
                self._complete.set()

    def wait(self) -> None:
        self._complete.wait()


class GroupCommitter:
    """Per-key (per map) leader election and batching of pending uploads, within one process."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._pending: dict[Any, list[Upload]] = {}
        self._leading: set[Any] = set()

    def submit(self, key: Any, upload: Upload, lock: Callable[[], Any],
               commit: Callable[[list[Upload]], None]) -> None:
        """Return once ``upload`` was committed (or refused) by some group. ``lock()`` is the map lock's
        context manager; ``commit(group)`` runs under it and must set every member's outcome."""
        with self._guard:
            self._pending.setdefault(key, []).append(upload)
            lead = key not in self._leading
            if lead:
                self._leading.add(key)
        if not lead:
            upload._done.wait()
            if not upload._lead:
                return  # committed by another upload's group
        group: list[Upload] = []
        try:
            with lock():
                with self._guard:
                    pending = self._pending.get(key, [])
                    group, rest = pending[:MAX_GROUP], pending[MAX_GROUP:]
                    if rest:
                        self._pending[key] = rest
                    else:
                        self._pending.pop(key, None)
                UPLOAD_GROUP_SIZE.observe(len(group))
                commit(group)
        except BaseException as e:
            for u in group:
                if u.error is None and u.out is None:
                    u.error = e
            if not group:  # the lock itself failed: this upload leaves the pending list with the error
                upload.error = e
                with self._guard:
                    mine = self._pending.get(key, [])
                    if upload in mine:
                        mine.remove(upload)
        finally:
            with self._guard:
                waiting = self._pending.get(key)
                if waiting:
                    nxt = waiting[0]  # leads the next group (it is not in this one)
                    nxt._lead = True
                    nxt._done.set()
                else:
                    self._leading.discard(key)
            for u in group:
                if u is not upload:
                    u._done.set()
