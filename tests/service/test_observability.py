"""What an operator scrapes: a real `scarf worker` serves its own Prometheus /metrics (the jobs it ran,
process_* and scarf_build_info) on SCARF_WORKER_METRICS_PORT; the API's /metrics has scarf_build_info and
the submaps of the stored maps by state."""

from __future__ import annotations

import platform
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from scarf_service.client import ScarfClient
from scarf_service.datasets.loader import load_dataset
from scarf_service.http.routes import ops
from scarf_service.storage.local import LocalStorage
from scarf_service.storage.records import MapState, SubmapRecord
from scarf_service.storage.repository import MapRepository
from tests.conftest import free_port
from tests.service.test_distributed_support import SMALL, SOURCE, Cluster

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def scrape(url: str) -> Samples:
    """Every sample of a Prometheus text page: (name, sorted labels) -> value."""
    r = httpx.get(url, timeout=10)
    assert r.status_code == 200, r.text
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(r.text) for s in fam.samples}


def value(samples: Samples, name: str, **labels: str) -> float:
    """The sum of the samples called ``name`` whose labels include ``labels``."""
    hits = [v for (n, ls), v in samples.items() if n == name and set(labels.items()) <= set(ls)]
    assert hits, f"no {name}{labels} in {sorted({n for n, _ in samples})}"
    return sum(hits)


def build_info(samples: Samples) -> dict[str, str]:
    [(labels, v)] = [(dict(ls), v) for (n, ls), v in samples.items() if n == "scarf_build_info"]
    assert v == 1
    return labels


def map_small_sequence(url: str, name: str) -> dict[str, Any]:
    """Map the first 8 frames of SOURCE through the API at ``url``; the map's status once it is idle."""
    ds = load_dataset(SOURCE)
    client = ScarfClient(url)
    try:
        m = client.create_map(name, SMALL)
        for i in range(8):
            client.upload(m["map_id"], ds.frame(i))
        client.flush(m["map_id"])
        return client.wait_idle(m["map_id"], timeout=240)
    finally:
        client.close()


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    c = Cluster(tmp_path)
    try:
        yield c
    finally:
        c.close()


@pytest.mark.redis
@pytest.mark.slow
def test_worker_serves_its_job_and_process_metrics(cluster: Cluster) -> None:
    port = free_port()
    worker = cluster._spawn("worker", ["worker"], cluster.env(SCARF_WORKER_METRICS_PORT=str(port),
                                                                SCARF_HOST="127.0.0.1"))
    _, api = cluster.start_api()
    cluster.wait_log(worker, "scarf worker ready")
    assert f"metrics on http://127.0.0.1:{port}/metrics" in worker.text()
    url = f"http://127.0.0.1:{port}/metrics"
    before = scrape(url)
    assert value(before, "scarf_job_seconds_count") == 0

    status = map_small_sequence(api, "watched")
    assert status["submaps"]["done"] >= 1, status

    after = scrape(url)
    # the worker ran every job (there is no other): depth and submap jobs at least, each timed here
    assert value(after, "scarf_job_seconds_count", kind="depth") >= status["submaps"]["done"]
    assert value(after, "scarf_job_seconds_count", kind="submap") >= status["submaps"]["done"]
    assert value(after, "scarf_job_seconds_sum") > 0
    assert value(after, "scarf_jobs_running") == 0  # idle now
    assert value(after, "scarf_worker_up") == 1
    assert value(after, "process_resident_memory_bytes") > 50e6  # torch and the models are loaded
    assert value(after, "process_cpu_seconds_total") > 0
    info = build_info(after)
    assert info["version"] == httpx.get(api + "/healthz").json()["version"]
    assert info["python"] == platform.python_version() and info["torch"] not in ("", "none")
    # the API's page has the same build and its own process; the job histograms of the API process stay empty
    api_page = scrape(api + "/metrics")
    assert build_info(api_page) == info
    assert value(api_page, "process_resident_memory_bytes") > 0
    assert value(api_page, "scarf_submaps", state="done") == status["submaps"]["done"]

    assert "scarf_worker_up" not in {n for n, _ in api_page}  # a worker's own health, not the API's

    # the compose healthcheck's test, as the container runs it
    check = f"curl -fsS {url} | grep -q '^scarf_worker_up 1'"
    curl = shutil.which("curl") is not None
    assert not curl or subprocess.run(["sh", "-c", check]).returncode == 0
    cluster.stop_redis()  # the worker lives on but cannot consume: its healthcheck fails
    assert value(scrape(url), "scarf_worker_up") == 0
    assert not curl or subprocess.run(["sh", "-c", check]).returncode == 1
    cluster.start_redis()
    t_end = time.monotonic() + 30
    while value(scrape(url), "scarf_worker_up") != 1:  # back once Redis is
        assert time.monotonic() < t_end, worker.text()[-2000:]
        time.sleep(0.5)

    cluster.close()  # SIGTERM: the worker stops its metrics server with the rest
    assert worker.popen.returncode == 0, worker.text()[-2000:]
    with pytest.raises(httpx.ConnectError):
        httpx.get(url, timeout=2)


@pytest.mark.redis
def test_worker_refuses_a_taken_metrics_port(cluster: Cluster) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        worker = cluster._spawn("worker", ["worker"], cluster.env(SCARF_WORKER_METRICS_PORT=str(port),
                                                                    SCARF_HOST="127.0.0.1"))
        assert worker.popen.wait(120) == 1
    assert "SCARF_WORKER_METRICS_PORT" in worker.text() and "scarf worker ready" not in worker.text()


def _state(**counts: int) -> MapState:
    st = MapState()
    for state, n in counts.items():
        for i in range(n):
            sid = f"{state}-{i}"
            st.submaps[sid] = SubmapRecord(submap_id=sid, session="s", keyframe_ids=["k"], anchor_keyframe_id="k",
                                           state=state)  # type: ignore[arg-type]
    return st


def test_submap_counts_read_every_tenants_maps_and_are_cached(tmp_path: Path) -> None:
    repo = MapRepository(LocalStorage(tmp_path))
    repo.put_state("a", "m1", _state(pending=2, done=3))
    repo.put_state("a", "m2", _state(processing=1, failed=1, done=1))
    repo.put_state("b", "m3", _state(failed=2))
    (tmp_path / "tenants" / "b" / "maps" / "empty").mkdir(parents=True)  # a map being created: no state yet
    assert ops.submap_counts(repo, ttl_s=0) == {"pending": 2, "processing": 1, "done": 4, "failed": 3}
    repo.put_state("b", "m3", _state(done=2))
    assert ops.submap_counts(repo, ttl_s=60) == {"pending": 2, "processing": 1, "done": 4, "failed": 3}  # cached
    assert ops.submap_counts(repo, ttl_s=0) == {"pending": 2, "processing": 1, "done": 6, "failed": 1}


@pytest.mark.slow
def test_api_metrics_count_submaps_by_state(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    srv = live_server_factory()
    page = scrape(srv.url + "/metrics")
    assert {s: value(page, "scarf_submaps", state=s) for s in ("pending", "processing", "done", "failed")} == \
        dict.fromkeys(("pending", "processing", "done", "failed"), 0)
    assert value(page, "process_resident_memory_bytes") > 0 and build_info(page)["version"]
    status = map_small_sequence(srv.url, "counted")
    done = status["submaps"]["done"]
    assert done >= 1
    time.sleep(ops.SUBMAP_COUNTS_TTL_S + 0.2)  # the count of the first scrape has expired
    page = scrape(srv.url + "/metrics")
    assert value(page, "scarf_submaps", state="done") == done
    assert value(page, "scarf_submaps", state="failed") == 0
    # a failure recorded in the stored state is seen at the next count
    repo = srv.app.state.components.repo
    with repo.map_lock("default", status["map_id"]):
        st = repo.get_state_for_update("default", status["map_id"])
        next(iter(st.submaps.values())).state = "failed"
        repo.put_state("default", status["map_id"], st)
    time.sleep(ops.SUBMAP_COUNTS_TTL_S + 0.2)
    page = scrape(srv.url + "/metrics")
    assert value(page, "scarf_submaps", state="done") == done - 1
    assert value(page, "scarf_submaps", state="failed") == 1
