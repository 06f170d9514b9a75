"""Distributed mode with real processes on loopback: a private Redis, 2 `scarf serve` and 3 `scarf worker`
processes sharing one data directory give the same map as the embedded mode; maps mapped concurrently
don't interfere and their map-level jobs run one at a time, in order."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from scarf_service.client import ScarfClient
from scarf_service.datasets.loader import load_dataset
from tests.service.test_distributed_support import SMALL, SOURCE, Cluster, assert_lane_order

pytestmark = [pytest.mark.redis, pytest.mark.slow]
N_FRAMES = 12


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Cluster, list[str]]]:
    """2 APIs and 3 workers: one for depth only (a GPU machine), one for the rest, one for everything."""
    c = Cluster(tmp_path_factory.mktemp("cluster"))
    try:
        urls = [c.start_api(wait=False)[1], c.start_api(wait=False)[1]]
        c.start_worker("depth", wait=False)
        c.start_worker("submap,map,assemble", wait=False)
        c.start_worker(None, wait=False)
        for p in c.procs:
            if p.name == "worker":
                c.wait_log(p, "scarf worker ready")
        _wait_http(urls)
        yield c, urls
    finally:
        c.close()


def _wait_http(urls: list[str]) -> None:
    import time

    import httpx

    t_end = time.monotonic() + 60
    for u in urls:
        while True:
            try:
                if httpx.get(u + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > t_end:
                raise RuntimeError(f"{u} did not start")
            time.sleep(0.1)


def _map_sequence(urls: list[str], source: str, name: str, n: int = N_FRAMES) -> tuple[str, dict]:
    """Upload ``n`` frames alternating between the APIs, flush through the last one, wait until idle."""
    ds = load_dataset(source)
    clients = [ScarfClient(u) for u in urls]
    m = clients[0].create_map(name, SMALL)
    for i in range(n):
        assert clients[i % len(clients)].upload(m["map_id"], ds.frame(i))["selected"]
    clients[-1].flush(m["map_id"])
    status = clients[0].wait_idle(m["map_id"], timeout=240)
    for c in clients:
        c.close()
    return m["map_id"], status


def _points(url: str, map_id: str, path: Path) -> np.ndarray:
    c = ScarfClient(url)
    c.download_map(map_id, path)
    c.close()
    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


def test_distributed_map_equals_embedded(cluster, live_server_factory, tmp_path) -> None:  # type: ignore[no-untyped-def]
    c, urls = cluster
    embedded = live_server_factory()
    emb_id, emb_status = _map_sequence([embedded.url], SOURCE, "embedded")
    dist_id, dist_status = _map_sequence(urls, SOURCE, "distributed")

    for st in (emb_status, dist_status):
        assert st["keyframes"] == {"received": N_FRAMES, "selected": N_FRAMES}
        assert st["submaps"]["done"] == st["submaps"]["total"] >= 3
        assert st["submaps"]["failed"] == 0 and st["last_error"] is None

    emb_subs = ScarfClient(embedded.url).submaps(emb_id)
    dist_subs = ScarfClient(urls[1]).submaps(dist_id)
    assert [s["submap_id"] for s in dist_subs] == [s["submap_id"] for s in emb_subs]
    assert [s["keyframe_ids"] for s in dist_subs] == [s["keyframe_ids"] for s in emb_subs]
    for d, e in zip(dist_subs, emb_subs, strict=True):
        assert d["point_count"] == pytest.approx(e["point_count"], rel=0.01)
        assert d["scale"] == pytest.approx(e["scale"], abs=1e-3)

    ds = load_dataset(SOURCE)
    p_emb = _points(embedded.url, emb_id, tmp_path / "emb.ply")
    p_dist = _points(urls[0], dist_id, tmp_path / "dist.ply")
    assert len(p_dist) == pytest.approx(len(p_emb), rel=0.02)
    d_emb = ds.world.distance_to_surface(p_emb)  # type: ignore[attr-defined]
    d_dist = ds.world.distance_to_surface(p_dist)  # type: ignore[attr-defined]
    assert np.median(d_dist) < 0.01
    assert np.median(d_dist) == pytest.approx(np.median(d_emb), abs=2e-3)
    assert ScarfClient(urls[0]).trajectory_tum(dist_id) == ScarfClient(embedded.url).trajectory_tum(emb_id)

    # map jobs ran one at a time, in order; the depth-only worker ran only depth jobs, the other none
    assert_lane_order(c.order_log("default", dist_id))
    depth_worker, rest_worker = c.procs[2], c.procs[3]
    assert "kind=depth" in depth_worker.text() + c.procs[4].text()
    assert all(f"kind={k}" not in depth_worker.text() for k in ("submap", "map", "assemble"))
    assert "kind=depth" not in rest_worker.text()

    # fleet-wide job metrics, read from Redis, are exported by either API
    metrics = ScarfClient(urls[1]).http.get("/metrics").text
    done = 'scarf_fleet_jobs_total{kind="submap",outcome="done"}'
    line = next(ln for ln in metrics.splitlines() if ln.startswith(done))
    assert float(line.split()[-1]) >= len(dist_subs)
    assert 'scarf_queue_depth{kind="depth"}' in metrics
    assert 'scarf_fleet_stage_seconds_count{stage="fusion"}' in metrics  # per-stage timings of the workers


def test_two_maps_concurrently_keep_order(cluster) -> None:  # type: ignore[no-untyped-def]
    c, urls = cluster
    sources = [SOURCE, "synthetic:corridor?frames=30&seed=2"]
    results: dict[int, tuple[str, dict]] = {}
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            results[i] = _map_sequence(urls[::-1] if i else urls, sources[i], f"concurrent-{i}")
        except BaseException as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert not errors, errors
    for i, (map_id, st) in results.items():
        assert st["keyframes"]["received"] == N_FRAMES
        assert st["submaps"]["done"] == st["submaps"]["total"] >= 3 and st["last_error"] is None
        # each map holds its own frames: its fused map lies on its own world's surface
        pts = _points(urls[i], map_id, c.tmp / f"concurrent-{i}.ply")
        world = load_dataset(sources[i]).world  # type: ignore[attr-defined]
        assert np.median(world.distance_to_surface(pts)) < 0.01
        log = c.order_log("default", map_id)
        n_map_jobs = int(c.redis().get(f"scarf:seq:default/{map_id}"))
        assert_lane_order(log, n_expected=n_map_jobs)
    assert results[0][0] != results[1][0]


def test_events_reach_every_api(cluster) -> None:  # type: ignore[no-untyped-def]
    """SSE on API #2 sees the keyframe events of uploads through API #1 and the workers' submap and map events."""
    import json as _json
    import time

    import httpx

    _, urls = cluster
    ds = load_dataset(SOURCE)
    up = ScarfClient(urls[0])
    m = up.create_map("events", SMALL)
    seen: list[tuple[str, dict]] = []
    ready = threading.Event()
    done = threading.Event()

    streams: list[httpx.Response] = []

    def listen() -> None:
        with httpx.stream("GET", f"{urls[1]}/v1/maps/{m['map_id']}/events", timeout=120) as r:
            streams.append(r)
            event = None
            try:
                for line in r.iter_lines():
                    if line.startswith("event: "):
                        event = line[7:]
                    elif line.startswith("data: ") and event:
                        seen.append((event, _json.loads(line[6:])))
                        ready.set()
            except (httpx.HTTPError, OSError, ValueError):
                if not done.is_set():  # closed by the test once it has seen enough; anything else is an error
                    raise

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    assert ready.wait(30)  # the initial status event: the stream is open
    for i in range(8):
        up.upload(m["map_id"], ds.frame(i))
    up.flush(m["map_id"])
    up.wait_idle(m["map_id"], timeout=240)
    time.sleep(1.0)  # the last events are in flight through Redis
    done.set()
    streams[0].close()
    t.join(20)
    assert not t.is_alive()
    kinds = [e for e, _ in seen]
    assert kinds.count("keyframe") == 8
    assert any(e == "submap" and d.get("state") == "done" for e, d in seen)
    assert "map" in kinds[1:]
    up.close()
