"""Crash recovery with real processes: a worker SIGKILLed in the middle of a job of each kind, the API
SIGKILLed and restarted mid-run (distributed and embedded), Redis restarted mid-run (append-only file).
Every time the map still completes and no accepted keyframe is lost."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import open3d as o3d
import pytest
from dramatiq.brokers.redis import RedisBroker

from scarf_service.client import ApiError, ScarfClient
from scarf_service.datasets.loader import load_dataset
from scarf_service.jobs.kinds import ASSEMBLE, DEPTH, JOB_KINDS
from scarf_service.jobs.payloads import AssemblePayload, new_job
from scarf_service.jobs.redis_queue import RedisQueue
from tests.conftest import free_port
from tests.service.test_distributed_support import SMALL, SOURCE, Cluster, Proc, assert_lane_order

pytestmark = [pytest.mark.redis, pytest.mark.slow]


def _upload_retrying(client: ScarfClient, map_id: str, frame: object, timeout: float = 120) -> dict:
    """Upload until a 2xx: connection errors and 5xx (the API is down or restarting) are retried."""
    t_end = time.monotonic() + timeout
    while True:
        try:
            return client.upload(map_id, frame)  # type: ignore[arg-type]
        except (httpx.TransportError, ApiError) as e:
            if (isinstance(e, ApiError) and e.status_code < 500) or time.monotonic() > t_end:
                raise
            time.sleep(0.2)


def _assert_complete(client: ScarfClient, map_id: str, n_frames: int, tmp_path, source: str = SOURCE,  # type: ignore[no-untyped-def]
                     timeout: float = 240) -> dict:
    st = client.wait_idle(map_id, timeout=timeout)
    assert st["keyframes"] == {"received": n_frames, "selected": n_frames}
    assert st["submaps"]["done"] == st["submaps"]["total"] >= 3
    assert st["submaps"]["failed"] == 0 and st["last_error"] is None
    client.download_map(map_id, tmp_path / "map.ply")
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "map.ply")).points)
    assert len(pts) > 1000
    assert np.median(load_dataset(source).world.distance_to_surface(pts)) < 0.01  # type: ignore[attr-defined]
    return st


def test_worker_sigkilled_mid_job_of_each_kind(tmp_path) -> None:  # type: ignore[no-untyped-def]
    c = Cluster(tmp_path, visibility_timeout_s=3.0)
    try:
        _, url = c.start_api()
        c.start_worker(wait=False)
        c.start_worker()
        client = ScarfClient(url)
        m = client.create_map("kill-workers", SMALL)
        map_id = m["map_id"]
        ds = load_dataset(SOURCE)
        interrupted: dict[str, str] = {}  # kind -> id of a job whose worker died before it finished
        n_frames = 0
        for _round in range(4):  # each round: more frames and a flush -> jobs of every kind
            for _ in range(8):
                client.upload(map_id, ds.frame(n_frames))
                n_frames += 1
            client.flush(map_id)
            while len(interrupted) < len(JOB_KINDS) and not client.map_status(map_id)["idle"]:
                for kind in JOB_KINDS:
                    if kind in interrupted:
                        continue
                    for jid, entry in c.running(kind).items():
                        proc = next((p for p in c.procs if p.pid == entry["pid"] and p.alive()), None)
                        if proc is None or entry["map_id"] != map_id:
                            continue  # a dead worker's entry, waiting for redelivery
                        c.kill(proc)
                        if jid in c.running(kind):  # still marked running: it died in the middle of the job
                            interrupted[kind] = jid
                        c.start_worker(wait=False)  # a replacement: the job goes to it or the other worker
                        break
                time.sleep(0.005)
            if len(interrupted) == len(JOB_KINDS):
                break
        assert set(interrupted) == set(JOB_KINDS), f"could not interrupt a job of every kind: {interrupted}"
        _assert_complete(client, map_id, n_frames, tmp_path)
        # the interrupted map job was started again and ended; map jobs never overlapped, in order
        log = c.order_log("default", map_id)
        assert ("end", next(s for e, s, j in log if j == interrupted["map"]), interrupted["map"]) in log
        assert_lane_order(log)
        client.close()
    finally:
        c.close()


def test_api_sigkilled_and_restarted_mid_run_distributed(tmp_path) -> None:  # type: ignore[no-untyped-def]
    c = Cluster(tmp_path)
    try:
        port = free_port()
        api, url = c.start_api(port=port)
        c.start_worker()
        client = ScarfClient(url, timeout=30)
        map_id = client.create_map("kill-api", SMALL)["map_id"]
        ds = load_dataset(SOURCE)
        n = 12
        accepted: list[str] = []

        def upload_all() -> None:
            for i in range(n):
                _upload_retrying(client, map_id, ds.frame(i))
                accepted.append(ds.frame(i).keyframe_id)

        t = threading.Thread(target=upload_all)
        t.start()
        while len(accepted) < 5:
            time.sleep(0.01)
        c.kill(api)  # mid-run: uploads in flight, jobs queued and running
        before = list(accepted)
        c.start_api(port=port)
        t.join(180)
        assert len(accepted) == n
        for kf in before:  # every keyframe accepted before the crash is still there
            assert client.http.get(f"/v1/maps/{map_id}/keyframes/{kf}").status_code == 200
        client.flush(map_id)
        _assert_complete(client, map_id, n, tmp_path)
        client.close()
    finally:
        c.close()


def test_embedded_api_sigkilled_mid_run_reconciles(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The embedded queue lives in the killed process: the restarted API's reconciliation pass finds the
    unfinished submaps in the data directory and enqueues them again."""
    c = Cluster(tmp_path)
    try:
        port = free_port()
        api, url = c.start_api(port=port, embedded=True)
        client = ScarfClient(url, timeout=30)
        map_id = client.create_map("kill-embedded", SMALL)["map_id"]
        ds = load_dataset(SOURCE)
        n = 16
        for i in range(n):
            client.upload(map_id, ds.frame(i))
        client.flush(map_id)
        while True:  # kill once some submaps are done and some are not
            sub = client.map_status(map_id)["submaps"]
            if sub["done"] >= 1:
                break
            time.sleep(0.01)
        c.kill(api)
        assert sub["done"] < sub["total"]
        api2, _ = c.start_api(port=port, embedded=True)
        st = _assert_complete(client, map_id, n, tmp_path)
        assert st["submaps"]["total"] == sub["total"]
        passes = [ln for ln in api2.text().splitlines() if "reconciliation: " in ln]
        # the start-up pass found the work (a periodic pass, every 30 s, may later find nothing left)
        assert passes and "nothing to do" not in passes[0], passes
        client.close()
    finally:
        c.close()


def test_redis_restarted_mid_run(tmp_path) -> None:  # type: ignore[no-untyped-def]
    c = Cluster(tmp_path)
    try:
        _, url = c.start_api()
        workers = [c.start_worker(wait=False), c.start_worker()]
        client = ScarfClient(url, timeout=90)
        map_id = client.create_map("restart-redis", SMALL)["map_id"]
        ds = load_dataset(SOURCE)
        n = 12
        for i in range(6):
            client.upload(map_id, ds.frame(i))
        t_end = time.monotonic() + 30
        while not any(c.running(k) for k in JOB_KINDS) and time.monotonic() < t_end:  # a job under way
            time.sleep(0.005)
        c.stop_redis()
        time.sleep(0.5)
        c.start_redis()  # same port and directory: the append-only file is replayed
        for i in range(6, n):
            _upload_retrying(client, map_id, ds.frame(i))
        client.flush(map_id)
        _assert_complete(client, map_id, n, tmp_path)
        assert all(w.alive() for w in workers)
        assert_lane_order(c.order_log("default", map_id))
        client.close()
    finally:
        c.close()


def _fetch_as(c: Cluster, broker_id: str, queue_name: str) -> list[bytes]:
    """Dramatiq's own fetch of one message of ``queue_name`` for the worker ``broker_id``, its reply thrown away:
    what a fetch that Redis executed, persisted and never answered (it was shut down first) leaves behind."""
    broker = RedisBroker(client=c.redis(), namespace="scarf:q")
    broker.broker_id = broker_id
    return list(broker.do_fetch(queue_name, 1))


def _one_worker_cluster(tmp_path: Path) -> Cluster:
    """A cluster whose worker Dramatiq never declares dead during a test (60 s visibility timeout), with
    reconciliation every 2 s: only the worker's own reclaim can give its lost messages back."""
    return Cluster(tmp_path, visibility_timeout_s=60.0, extra_env={"SCARF_RECONCILE_INTERVAL_S": "2"})


def _one_worker_map(c: Cluster, name: str) -> tuple[Proc, str, ScarfClient, str]:
    """Start the API and one worker of ``c``, create map ``name``: (worker, its broker id, client, map id)."""
    _, url = c.start_api()
    worker = c.start_worker()
    broker_id = c.broker_id(worker)
    client = ScarfClient(url, timeout=90)
    return worker, broker_id, client, client.create_map(name, SMALL)["map_id"]


@pytest.mark.parametrize("restart", [True, False], ids=["redis-restarted", "connection-kept"])
def test_redis_restart_loses_no_message_of_an_unanswered_fetch(tmp_path, restart: bool) -> None:  # type: ignore[no-untyped-def]
    """Redis shut down (SIGTERM) after running a worker's fetch but before sending its reply: the message is in
    the worker's acknowledgement set, not in the worker. The worker heartbeats on, so Dramatiq never gives it back,
    and the job stays outstanding, so reconciliation does not enqueue it again: the worker reclaims it when it
    reconnects. (The long visibility timeout keeps Dramatiq's dead-worker recovery out of it.) ``connection-kept``:
    the same lost reply with no connection error for the worker to see (as where its client's health check
    reconnects an idle connection silently): its consumers' periodic sweep gives the message back."""
    c = _one_worker_cluster(tmp_path)
    try:
        worker, broker_id, client, map_id = _one_worker_map(c, "unanswered-fetch")
        ds = load_dataset(SOURCE)
        n, n_sent = 12, 0
        os.kill(worker.pid, signal.SIGSTOP)  # the worker fetches nothing meanwhile
        try:
            while not c.redis().llen(f"scarf:q:{DEPTH}"):  # uploads until a depth job is queued
                assert n_sent < n, "no depth job queued"
                client.upload(map_id, ds.frame(n_sent))
                n_sent += 1
            assert _fetch_as(c, broker_id, DEPTH)
            if restart:
                c.stop_redis()
        finally:
            os.kill(worker.pid, signal.SIGCONT)
        if restart:
            c.start_redis()
        for i in range(n_sent, n):
            _upload_retrying(client, map_id, ds.frame(i))
        client.flush(map_id)
        _assert_complete(client, map_id, n, tmp_path, timeout=90)
        assert not c.redis().keys("scarf:q:__acks__.*")  # nothing left delivered but unacknowledged
        client.close()
    finally:
        c.close()


def test_redis_restart_loses_no_delayed_message(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A worker holds a delayed message (a retry's back-off, a delayed job) in memory until it is due, and Dramatiq
    forgets it when the consumer's connection drops: the worker gives it back to the queue when it reconnects."""
    c = _one_worker_cluster(tmp_path)
    try:
        _, broker_id, client, map_id = _one_worker_map(c, "delayed-message")
        ds = load_dataset(SOURCE)
        n = 6
        for i in range(n):
            client.upload(map_id, ds.frame(i))
        client.flush(map_id)
        client.wait_idle(map_id, timeout=90)
        queue = RedisQueue(c.redis_url, visibility_timeout_s=60.0)
        queue.enqueue(new_job(ASSEMBLE, "default", map_id, AssemblePayload()), delay=5.0)
        held = f"scarf:q:__acks__.{broker_id}.{ASSEMBLE}.DQ"
        t_end = time.monotonic() + 10
        while not c.redis().scard(held):  # fetched: the worker holds it until it is due
            assert time.monotonic() < t_end, "the worker did not fetch the delayed message"
            time.sleep(0.01)
        c.stop_redis()
        time.sleep(0.5)
        c.start_redis()
        st = client.wait_idle(map_id, timeout=60)  # the job ran: the map is idle again
        assert st["submaps"]["done"] == st["submaps"]["total"]
        assert queue.join(timeout=1)
        assert not c.redis().keys("scarf:q:__acks__.*")
        client.close()
    finally:
        c.close()
