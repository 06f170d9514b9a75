"""The job layer's guarantees, with real threads, a real Redis server and real storage: map jobs of one
map run one at a time in enqueue order (embedded and Redis), failing jobs retry with back-off and then
fail once with the error visible in the map status, reconciliation re-enqueues unfinished work."""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from scarf_service.client import ScarfClient
from scarf_service.compose import build, build_service, start_workers
from scarf_service.config import load_settings
from scarf_service.datasets.loader import load_dataset
from scarf_service.jobs.kinds import DEPTH, MAP, SUBMAP
from scarf_service.jobs.queue import EmbeddedQueue, Job, JobQueue
from scarf_service.jobs.reconcile import reconcile
from scarf_service.jobs.redis_queue import RedisQueue
from scarf_service.schemas import KeyframeMeta
from tests.service.test_distributed_support import SMALL, SOURCE, Cluster, assert_lane_order


class Recorder:
    """A job handler that logs start/end per map, sleeps a little, and fails jobs marked to fail."""

    def __init__(self, fail_times: int = 0) -> None:
        self.events: dict[str, list[tuple[str, int, str]]] = {}
        self.calls: dict[str, list[float]] = {}
        self.failures: list[tuple[str, str]] = []
        self.fail_times = fail_times
        self._lock = threading.Lock()

    def __call__(self, job: Job) -> None:
        with self._lock:
            self.calls.setdefault(job.job_id, []).append(time.monotonic())
            n_calls = len(self.calls[job.job_id])
            if job.kind == MAP:
                self.events.setdefault(job.map_id, []).append(("start", job.seq, job.job_id))
        time.sleep(0.02)
        with self._lock:
            if job.kind == MAP:
                self.events[job.map_id].append(("end", job.seq, job.job_id))
        if job.payload.get("fail") and n_calls <= self.fail_times:
            raise RuntimeError(f"planned failure {n_calls}")

    def on_failure(self, job: Job, exc: BaseException) -> None:
        with self._lock:
            self.failures.append((job.job_id, str(exc)))


def _wait(pred, timeout: float = 30.0) -> None:  # type: ignore[no-untyped-def]
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise TimeoutError("condition not met")
        time.sleep(0.02)


@pytest.fixture
def redis_queue(tmp_path) -> Iterator[RedisQueue]:  # type: ignore[no-untyped-def]
    c = Cluster(tmp_path)
    q = RedisQueue(c.redis_url, visibility_timeout_s=3, retries=2, backoff_s=0.1)
    try:
        yield q
    finally:
        q.stop()
        c.close()


def _order_and_retries(q: JobQueue, threads_started, growing_backoff: bool = True) -> Recorder:  # type: ignore[no-untyped-def]
    rec = Recorder(fail_times=10)
    threads_started(rec)
    for i in range(8):
        for m in ("m-a", "m-b"):
            q.enqueue(Job(kind=MAP, tenant="t", map_id=m, payload={"i": i}))
            q.enqueue(Job(kind=DEPTH, tenant="t", map_id=m, payload={"i": i}))
    failing = Job(kind=SUBMAP, tenant="t", map_id="m-a", payload={"fail": True})
    q.enqueue(failing)
    _wait(lambda: not q.busy_maps())
    for m in ("m-a", "m-b"):
        assert_lane_order(rec.events[m], n_expected=8)
    # 1 run + 2 retries with growing back-off, then on_failure exactly once
    calls = rec.calls[failing.job_id]
    assert len(calls) == 3
    assert calls[1] - calls[0] > 0.04 and calls[2] - calls[1] > 0.04
    if growing_backoff:  # (Dramatiq adds jitter to its back-off)
        assert calls[2] - calls[1] > calls[1] - calls[0]
    assert rec.failures == [(failing.job_id, "planned failure 3")]
    assert q.pending() == 0
    return rec


def test_embedded_queue_orders_map_jobs_and_retries() -> None:
    q = EmbeddedQueue(workers=4, retries=2, backoff_s=0.1, nice=5)
    try:
        _order_and_retries(q, lambda rec: q.start(rec, rec.on_failure))
        if sys.platform == "linux":  # the workers carry their names at the OS level (top -H, /proc), apart from the API
            names = sorted(Path(f"/proc/self/task/{t.native_id}/comm").read_text().strip() for t in q._threads)
            assert names == [f"scarf-worker-{i}" for i in range(4)]
            # ... and run at a lower priority than the process's other threads (the API's)
            mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            assert {os.getpriority(os.PRIO_PROCESS, t.native_id) for t in q._threads if t.native_id} == \
                {min(19, mine + 5)}
    finally:
        q.stop()


@pytest.mark.redis
def test_redis_queue_orders_map_jobs_and_retries(redis_queue: RedisQueue) -> None:
    q = redis_queue
    _order_and_retries(q, lambda rec: q.start(rec, rec.on_failure, threads=4), growing_backoff=False)
    stats = q.stats()
    assert stats["submap:retries"] == 2 and stats["submap:failed"] == 1
    assert stats["map:done"] == 16 and stats["depth:done"] == 16
    assert len(q.waits()) == 33


def test_failing_submap_is_marked_failed_with_the_error(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    """`da3` without weights fails every attempt: after the retries the submap is failed, the error shown."""
    server = live_server_factory(job_retries=1)
    client = ScarfClient(server.url)
    m = client.create_map("fails", {**SMALL, "depth_source": "da3"})
    ds = load_dataset(SOURCE)
    for i in range(4):
        client.upload(m["map_id"], ds.frame(i))
    st = client.wait_idle(m["map_id"], timeout=60)
    assert st["submaps"]["failed"] == 1 and st["submaps"]["done"] == 0
    assert "da3" in st["last_error"]
    sub = client.submaps(m["map_id"])[0]
    assert sub["state"] == "failed" and "da3" in sub["error"]
    client.close()


@pytest.mark.slow  # two services map a sequence
def test_reconciliation_enqueues_unfinished_work(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Keyframes stored and batched, but the process died before any job ran: a new process's
    reconciliation enqueues a DEPTH job per unfinished submap (and nothing twice), and the map completes."""
    settings = load_settings(data_dir=tmp_path / "data", redis_url=None, api_keys=None, api_keys_file=None)
    ds = load_dataset(SOURCE)
    from scarf_service.client import keyframe_parts

    first = build_service(settings)  # its queue is never started: "killed" before working
    map_id = first.create_map("default", "reconcile", SMALL).map_id
    for i in range(8):
        parts = keyframe_parts(ds.frame(i), jpeg=False)
        meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
        first.add_keyframe("default", map_id, ds.frame(i).keyframe_id, meta, parts["image"][1], parts["depth"][1])
    first.flush("default", map_id)
    n_submaps = len(first.submaps("default", map_id))

    second_app = build(settings)
    second = second_app.service
    counts = reconcile(second.repo, second.queue)
    assert counts[DEPTH] == n_submaps >= 2
    assert reconcile(second.repo, second.queue)[DEPTH] == 0  # already queued: not again
    start_workers(second_app, counted=False)
    try:
        assert second.queue.join(timeout=120)
    finally:
        second.queue.stop()
    st = second.status("default", map_id)
    assert st.submaps.done == n_submaps and st.idle
    assert reconcile(second.repo, second.queue)[DEPTH] == 0  # done: nothing to do


def test_reconciliation_reads_the_queue_once_per_pass(tmp_path, redis_queue: RedisQueue,  # type: ignore[no-untyped-def]
                                                      monkeypatch) -> None:
    """Three maps whose submaps lost their jobs (stored, never enqueued): one pass enqueues each exactly once into
    Redis from a single read of the outstanding jobs, not one read per map; the next pass finds them all
    outstanding and enqueues nothing."""
    from scarf_service.client import keyframe_parts

    settings = load_settings(data_dir=tmp_path / "data", redis_url=None, api_keys=None, api_keys_file=None)
    ds = load_dataset(SOURCE)
    svc = build_service(settings)  # its embedded queue is never started: the jobs it holds are "lost"
    n_submaps = 0
    for k in range(3):
        map_id = svc.create_map("default", f"m{k}", SMALL).map_id
        for i in range(8):
            parts = keyframe_parts(ds.frame(i), jpeg=False)
            meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
            svc.add_keyframe("default", map_id, ds.frame(i).keyframe_id, meta, parts["image"][1], parts["depth"][1])
        svc.flush("default", map_id)
        n_submaps += len(svc.submaps("default", map_id))
    reads = {"all": 0, "one map": 0}
    by_map, one_map = redis_queue.outstanding_by_map, redis_queue.outstanding

    def counted_all() -> dict[tuple[str, str], list[Job]]:
        reads["all"] += 1
        return by_map()

    def counted_one(tenant: str, map_id: str) -> list[Job]:
        reads["one map"] += 1
        return one_map(tenant, map_id)

    monkeypatch.setattr(redis_queue, "outstanding_by_map", counted_all)
    monkeypatch.setattr(redis_queue, "outstanding", counted_one)
    counts = reconcile(svc.repo, redis_queue, sweep=False)
    assert counts[DEPTH] == n_submaps >= 6
    assert reads == {"all": 1, "one map": 0}
    assert sum(len(v) for v in redis_queue.outstanding_by_map().values()) == n_submaps
    reads["all"] = 0
    assert reconcile(svc.repo, redis_queue, sweep=False)[DEPTH] == 0
    assert reads == {"all": 1, "one map": 0}
