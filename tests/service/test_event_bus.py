"""The event bus in distributed mode (real Redis): publishing only queues, one publisher thread sends in order,
``stop`` sends what is still queued."""

from __future__ import annotations

import json
import threading
import time
import uuid

import pytest
import redis

from scarf_service.jobs import events
from scarf_service.jobs.events import EventBus


def _listen(url: str) -> tuple[redis.client.PubSub, list[dict[str, object]], threading.Thread, threading.Event]:
    """A raw Redis subscriber of the bus's channel, collecting messages in a thread until its event is set."""
    ps = redis.Redis.from_url(url).pubsub(ignore_subscribe_messages=True)
    ps.subscribe(events.CHANNEL)
    got: list[dict[str, object]] = []
    done = threading.Event()

    def run() -> None:
        while not done.is_set():
            msg = ps.get_message(timeout=0.1)
            if msg and msg.get("type") == "message":
                got.append(json.loads(msg["data"]))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    time.sleep(0.2)  # subscribed before anything is published
    return ps, got, t, done


def test_events_from_many_threads_arrive_once_each_in_publish_order(redis_url: str) -> None:
    ps, got, t, done = _listen(redis_url)
    bus = EventBus(redis_url)
    tag = uuid.uuid4().hex
    n_threads, per_thread = 4, 150

    def produce(k: int) -> None:
        for i in range(per_thread):
            bus.publish({"tenant": tag, "map_id": f"m{k}", "event": "keyframe", "data": {"i": i}})

    threads = [threading.Thread(target=produce, args=(k,)) for k in range(n_threads)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    deadline = time.monotonic() + 10
    mine = []
    while time.monotonic() < deadline:
        mine = [m for m in got if m["tenant"] == tag]
        if len(mine) >= n_threads * per_thread:
            break
        time.sleep(0.05)
    done.set()
    t.join()
    ps.close()
    bus.stop()
    assert len(mine) == n_threads * per_thread
    for k in range(n_threads):  # each producer's events in the order it published them
        seq = [m["data"]["i"] for m in mine if m["map_id"] == f"m{k}"]  # type: ignore[index]
        assert seq == list(range(per_thread))


def test_stop_sends_every_queued_event(redis_url: str) -> None:
    ps, got, t, done = _listen(redis_url)
    bus = EventBus(redis_url)
    tag = uuid.uuid4().hex
    for i in range(300):
        bus.publish({"tenant": tag, "map_id": "m", "event": "submap", "data": {"i": i}})
    bus.stop()  # returns once the queue is sent
    time.sleep(0.5)  # delivery to the subscriber
    done.set()
    t.join()
    ps.close()
    assert [m["data"]["i"] for m in got if m["tenant"] == tag] == list(range(300))  # type: ignore[index]


def test_an_unreachable_redis_loses_events_without_raising() -> None:
    bus = EventBus("redis://127.0.0.1:1/0")  # nothing listens there
    bus.publish({"tenant": "t", "map_id": "m", "event": "keyframe", "data": {}})  # queued: returns at once
    thread = bus._publisher
    assert thread is not None
    bus.stop()  # the failed send is logged, the thread ends
    assert not thread.is_alive()


@pytest.mark.parametrize("n", [1, 3])
def test_embedded_bus_delivers_synchronously(n: int) -> None:
    bus = EventBus(None)
    for i in range(n):
        bus.publish({"tenant": "t", "map_id": "m", "event": "keyframe", "data": {"i": i}})
    kept = list(bus._history[("t", "m")])
    assert [m["data"]["i"] for m in kept] == list(range(n))
