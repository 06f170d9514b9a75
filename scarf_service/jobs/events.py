"""Live map events (keyframe, submap, map, trajectory, error) fanned out to SSE subscribers."""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from collections import defaultdict


class EventBus:
    """In-process publish/subscribe keyed by (tenant, map_id). Thread-safe publish, asyncio subscribers."""

    def __init__(self) -> None:
        self._subs: dict[tuple[str, str], set[tuple[asyncio.AbstractEventLoop, asyncio.Queue]]] = defaultdict(set)
        self._lock = threading.Lock()
        self._ids = itertools.count(1)

    def publish(self, event: dict) -> None:
        """``event`` = {tenant, map_id, event, data}. Adds an id and a timestamp."""
        key = (event["tenant"], event["map_id"])
        msg = {"id": next(self._ids), "event": event["event"], "data": {**event["data"], "map_id": key[1],
                                                                        "ts": time.time()}}
        with self._lock:
            subs = list(self._subs.get(key, ()))
        for loop, q in subs:
            loop.call_soon_threadsafe(self._put, q, msg)

    @staticmethod
    def _put(q: asyncio.Queue, msg: dict) -> None:
        if q.qsize() < 1000:  # a slow client loses events rather than growing memory
            q.put_nowait(msg)

    def subscribe(self, tenant: str, map_id: str) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue()
        with self._lock:
            self._subs[(tenant, map_id)].add((asyncio.get_running_loop(), q))
        return q

    def unsubscribe(self, tenant: str, map_id: str, q: asyncio.Queue) -> None:
        with self._lock:
            self._subs[(tenant, map_id)] = {s for s in self._subs[(tenant, map_id)] if s[1] is not q}
