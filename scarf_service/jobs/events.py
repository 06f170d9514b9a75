"""Live map events (keyframe, submap, map, trajectory, error) fanned out to SSE subscribers.

Embedded mode: an in-process publish/subscribe. Distributed mode (``redis_url``): every process (API
or worker) publishes to one Redis pub/sub channel and every API process relays that channel to its own
subscribers, so an SSE client sees the events of all workers and all API processes.

Each process numbers the events it delivers (SSE ``id``) and keeps the latest ``HISTORY`` of each map, so that a
client reconnecting with ``Last-Event-ID`` gets the events it missed and nothing twice. Ids start at the
process's start time in microseconds: a client that reconnects to a restarted API process with an older id gets
that process's whole history rather than nothing. Ids are per process: behind several API processes, a map's
stream should be routed to one of them (or a reconnect may miss or repeat events).

In distributed mode ``publish`` only queues the event: one publisher thread per process sends every event queued by
then in one pipelined round trip, in publish order, so that an upload's thread never waits on Redis for its event
(measured: 8 % of an upload's time in the 50-map fleet cell, docs/benchmarks.md). ``stop`` (and the process's exit)
sends what is still queued.
"""

from __future__ import annotations

import asyncio
import atexit
import itertools
import json
import logging
import queue
import threading
import time
from collections import OrderedDict, defaultdict, deque
from typing import Any

log = logging.getLogger("scarf.events")
CHANNEL = "scarf:events"
EventQueue = asyncio.Queue[dict[str, Any]]  # one SSE subscriber's messages
HISTORY = 512  # events kept per map for reconnecting subscribers
HISTORY_MAPS = 256  # maps whose events are kept (the least recently active are dropped first)
PUBLISH_BATCH = 512  # events sent in one pipelined round trip at most
FLUSH_S = 2.0  # how long ``stop`` waits for the queued events to be sent
_STOP = object()  # the publisher thread's last message


class EventBus:
    """Publish/subscribe keyed by (tenant, map_id). Thread-safe publish, asyncio subscribers."""

    def __init__(self, redis_url: str | None = None) -> None:
        self._subs: dict[tuple[str, str], set[tuple[asyncio.AbstractEventLoop, EventQueue]]] = defaultdict(set)
        self._lock = threading.Lock()
        self._ids = itertools.count(int(time.time() * 1e6))
        self._history: OrderedDict[tuple[str, str], deque[dict[str, Any]]] = OrderedDict()
        self._redis = None
        self._relay: threading.Thread | None = None
        self._stop = threading.Event()
        self._outbox: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._publisher: threading.Thread | None = None
        self._publisher_guard = threading.Lock()
        if redis_url:
            import redis

            self._redis = redis.Redis.from_url(redis_url, socket_connect_timeout=2, socket_timeout=5)

    def publish(self, event: dict[str, Any]) -> None:
        """``event`` = {tenant, map_id, event, data}. Never raises: a lost event must not fail a job. Distributed
        mode: queued for the publisher thread (started on first use)."""
        if self._redis is None:
            self._dispatch(event)
            return
        if self._publisher is None:
            self._start_publisher()
        self._outbox.put(event)

    def _start_publisher(self) -> None:
        with self._publisher_guard:
            if self._publisher is not None:
                return
            self._publisher = threading.Thread(target=self._publish_loop, name="scarf-publish", daemon=True)
            self._publisher.start()
            atexit.register(self._flush)

    def _publish_loop(self) -> None:
        """Send the queued events to Redis: every event queued by now (up to ``PUBLISH_BATCH``) in one pipeline,
        in publish order, until ``_STOP``."""
        assert self._redis is not None
        while True:
            batch = [self._outbox.get()]
            while len(batch) < PUBLISH_BATCH:
                try:
                    batch.append(self._outbox.get_nowait())
                except queue.Empty:
                    break
            last = any(ev is _STOP for ev in batch)
            events = [ev for ev in batch if isinstance(ev, dict)]
            if events:
                try:
                    pipe = self._redis.pipeline(transaction=False)
                    for ev in events:
                        pipe.publish(CHANNEL, json.dumps(ev, default=str))
                    pipe.execute()
                except Exception as e:
                    log.warning("%d events not published (%s ...): %s", len(events), events[0].get("event"), e)
            if last:
                return

    def _flush(self) -> None:
        """Send what is queued (at most ``FLUSH_S``) and end the publisher thread."""
        with self._publisher_guard:
            thread, self._publisher = self._publisher, None
        if thread is not None and thread.is_alive():
            self._outbox.put(_STOP)
            thread.join(FLUSH_S)

    def _dispatch(self, event: dict[str, Any]) -> None:
        key = (event["tenant"], event["map_id"])
        with self._lock:
            msg = {"id": next(self._ids), "event": event["event"],
                   "data": {**event["data"], "map_id": key[1], "ts": time.time()}}
            kept = self._history.pop(key, None) or deque(maxlen=HISTORY)
            kept.append(msg)
            self._history[key] = kept  # now the most recent
            while len(self._history) > HISTORY_MAPS:
                self._history.popitem(last=False)
            subs = list(self._subs.get(key, ()))
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(self._put, q, msg)
            except RuntimeError:  # the subscriber's loop is closed
                continue

    def start_relay(self) -> None:
        """Distributed mode: relay the Redis channel to this process's subscribers (a daemon thread that
        reconnects after Redis restarts)."""
        if self._redis is None or self._relay is not None:
            return

        client = self._redis

        def run() -> None:
            while not self._stop.is_set():
                try:
                    ps = client.pubsub(ignore_subscribe_messages=True)
                    ps.subscribe(CHANNEL)
                    while not self._stop.is_set():
                        msg = ps.get_message(timeout=1.0)
                        if msg and msg.get("type") == "message":
                            self._dispatch(json.loads(msg["data"]))
                except Exception as e:
                    log.warning("event relay interrupted: %s", e)
                    self._stop.wait(1.0)

        self._relay = threading.Thread(target=run, name="scarf-events", daemon=True)
        self._relay.start()

    def stop(self) -> None:
        self._stop.set()
        self._flush()

    @staticmethod
    def _put(q: EventQueue, msg: dict[str, Any]) -> None:
        if q.qsize() < 1000:  # a slow client loses events rather than growing memory
            q.put_nowait(msg)

    def subscribe(self, tenant: str, map_id: str, after: int | None = None) -> tuple[EventQueue, list[dict[str, Any]]]:
        """A queue of the map's coming events and, with ``after`` (a Last-Event-ID), the kept events newer than
        it, taken under the same lock: none is missed or given twice."""
        q: EventQueue = asyncio.Queue()
        with self._lock:
            self._subs[(tenant, map_id)].add((asyncio.get_running_loop(), q))
            missed = [] if after is None else [m for m in self._history.get((tenant, map_id), ()) if m["id"] > after]
        return q, missed

    def unsubscribe(self, tenant: str, map_id: str, q: EventQueue) -> None:
        with self._lock:
            self._subs[(tenant, map_id)] = {s for s in self._subs[(tenant, map_id)] if s[1] is not q}
