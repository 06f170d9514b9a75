"""Black-box faults and races: a map deleted while its job runs. Real uvicorn servers on loopback with their
embedded worker, real files; the race is made deterministic by deleting from inside the job."""

from __future__ import annotations

import time
from typing import Any

import httpx
import pytest

from scarf_service.jobs.tasks import JobRunner
from tests.service.api_support import SMALL_MAP, depth_png, healthz_probe, jpeg, meta, upload


def test_a_map_deleted_mid_job_leaves_nothing_on_disk(live_server, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """DELETE answered 204 while the submap job ran; the job then wrote ``submaps/sm-000000.npz`` into the
    deleted map's folder, which stayed there for good (nothing of the map is reachable, the bytes never freed).
    Seen black-box with uploads racing a DELETE; here the DELETE is sent from inside the job, after the build."""
    build = JobRunner._build_submap
    deleted: list[int] = []

    def build_then_delete(self: JobRunner, tenant: str, map_id: str, *args: Any, **kw: Any) -> Any:
        sm = build(self, tenant, map_id, *args, **kw)
        deleted.append(httpx.delete(f"{live_server.url}/v1/maps/{map_id}", timeout=30).status_code)
        return sm

    monkeypatch.setattr(JobRunner, "_build_submap", build_then_delete)
    c = httpx.Client(base_url=live_server.url, timeout=30)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 3}}).json()["map_id"]
    d = ("d.png", depth_png(), "image/png")
    for i in range(3):
        assert upload(c, m, f"kf-{i}", meta(i), jpeg(seed=i), depth=d).status_code == 201
    t_end = time.monotonic() + 30
    while not deleted:
        assert time.monotonic() < t_end, "the submap job never ran"
        time.sleep(0.02)
    assert deleted == [204]
    folder = live_server.data_dir / "tenants" / "default" / "maps" / m
    t_end = time.monotonic() + 10  # the job ends right after the build
    while folder.exists() and time.monotonic() < t_end:
        time.sleep(0.05)
    assert not folder.exists(), sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))
    assert c.get(f"/v1/maps/{m}").status_code == 404
    assert c.get("/healthz").status_code == 200


def _wait(pred, timeout: float = 20.0) -> bool:  # type: ignore[no-untyped-def]
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_a_correction_answered_503_is_still_rebuilt(live_server, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """The queue unreachable (Redis down) right after a trajectory update was stored: the PUT answered 503 but
    the poses were applied; the client's re-send was a no-op (the same version) and the rebuild of the submap
    that the correction bent was never queued, by the re-send or by reconciliation. Black-box: Redis killed
    during PUT /trajectory; here the queue refuses that one job."""
    from scarf_service.jobs.kinds import MAP
    from scarf_service.jobs.queue import EmbeddedQueue
    from scarf_service.jobs.redis_queue import QueueUnavailableError

    enqueue = EmbeddedQueue.enqueue
    refused: list[str] = []

    def flaky(self: EmbeddedQueue, job: Any, delay: float = 0.0) -> str:
        if job.kind == MAP and job.payload.get("trajectory_update") and not refused:
            refused.append(job.job_id)
            raise QueueUnavailableError("the job queue (Redis) is unreachable: test")
        return enqueue(self, job, delay)

    c = httpx.Client(base_url=live_server.url, timeout=30)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 3}}).json()["map_id"]
    d = ("d.png", depth_png(), "image/png")
    for i in range(3):
        assert upload(c, m, f"kf-{i}", meta(i), jpeg(seed=i), depth=d).status_code == 201
    assert _wait(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "done", 60)
    assert c.get(f"/v1/maps/{m}/submaps").json()[0]["version"] == 1
    monkeypatch.setattr(EmbeddedQueue, "enqueue", flaky)
    bend = {"poses": [{"keyframe_id": "kf-1", "position": [0.1, 0.05, 0.0], "orientation_xyzw": [0, 0, 0, 1]}]}
    assert c.put(f"/v1/maps/{m}/trajectory", json=bend).status_code == 503
    assert refused
    r = c.put(f"/v1/maps/{m}/trajectory", json=bend)  # the client's retry after the 503
    assert r.status_code == 202 and r.json()["trajectory_version"] == 1
    # reconciliation passes, as its timer runs them (a pass leaves the map alone while any of its jobs is queued,
    # e.g. the fused-map job of the first submap on a loaded machine; a later pass then queues the rebuild)

    def rebuilt() -> bool:
        assert c.post(f"/v1/maps/{m}/reconcile").status_code == 200
        return bool(_wait(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["version"] == 2, 2.0))

    assert _wait(rebuilt, 60), c.get(f"/v1/maps/{m}/submaps").json()[0]
    assert c.get(f"/v1/maps/{m}").json()["idle"] or _wait(lambda: c.get(f"/v1/maps/{m}").json()["idle"])


def test_metrics_are_served_without_redis(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    """Redis down: GET /metrics answered 503 (the scrape failed just when an operator needs it) after reading the
    queue depth on the event loop, with its retries: every other request (GET /healthz) waited 0.7 s meanwhile."""
    from tests.conftest import free_port

    srv = live_server_factory(redis_url=f"redis://127.0.0.1:{free_port()}/0")
    with healthz_probe(srv.url) as latencies:
        c = httpx.Client(base_url=srv.url, timeout=30)
        t0 = time.monotonic()
        r = c.get("/metrics")
        took = time.monotonic() - t0
        time.sleep(0.1)
    assert r.status_code == 200, r.text[:300]
    assert "scarf_submaps{" in r.text  # the rest of the metrics, from storage
    # the event loop answered other requests meanwhile (blocked, it answers at most the one in flight; a max
    # latency against the call's duration flaked under CI load: one 0.73 s stall in a 1.45 s call)
    assert latencies.answered_within(t0, t0 + took) >= 5, (sorted(latencies)[-3:], took)


def test_a_correction_refused_for_a_full_disk_stores_nothing(live_server_factory, tmpfs) -> None:  # type: ignore[no-untyped-def]
    """A disk with room for one more small file: PUT /trajectory answered 507 ("nothing was stored") but had
    written the new poses (trajectory.npz) before the state that names their version failed: GET trajectory
    served the refused correction under the old version, and no rebuild was queued for it."""
    import os

    disk = tmpfs("2m")
    srv = live_server_factory(data_dir=disk, min_free_bytes=0, embedded_workers=0)
    c = httpx.Client(base_url=srv.url, timeout=30)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 8}}).json()["map_id"]
    for i in range(3):
        assert upload(c, m, f"kf-{i}", meta(i), jpeg(seed=i)).status_code == 201
    fill = disk / "fill"
    seen = set()
    for pages in range(5):  # leave 0, 1, 2, ... blocks free, then send a correction
        st = os.statvfs(disk)
        fill.write_bytes(bytes(max(0, st.f_bavail * st.f_frsize - pages * st.f_frsize)))
        before = c.get(f"/v1/maps/{m}/trajectory").json()
        body = {"poses": [{"keyframe_id": "kf-1", "position": [5.0 + pages, 0, 0], "orientation_xyzw": [0, 0, 0, 1]}]}
        r = c.put(f"/v1/maps/{m}/trajectory", json=body)
        after = c.get(f"/v1/maps/{m}/trajectory").json()
        fill.unlink()
        seen.add(r.status_code)
        if r.status_code == 507:
            assert after == before, (pages, before["poses"][1], after["poses"][1])
        else:
            assert r.status_code == 202, r.text
            assert after["trajectory_version"] == before["trajectory_version"] + 1
            assert after["poses"][1]["position"] == [5.0 + pages, 0.0, 0.0]
    assert seen == {202, 507}
    assert c.get("/healthz").status_code == 200


def test_an_upload_across_a_delete_leaves_nothing_on_disk(live_server, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """An upload committed, then the map was deleted, then the upload wrote the keyframe's meta.json (outside the
    map lock): the deleted map's folder came back with it and stayed, and the upload answered 201 for a map that
    is gone. Here the DELETE is sent from inside the upload, right before meta.json is written."""
    from scarf_service.storage.repository import MapRepository

    put = MapRepository.put_keyframe
    deleted: list[int] = []

    def delete_then_put(self: MapRepository, tenant: str, map_id: str, *args: Any, **kw: Any) -> Any:
        if not deleted:
            deleted.append(httpx.delete(f"{live_server.url}/v1/maps/{map_id}", timeout=30).status_code)
        return put(self, tenant, map_id, *args, **kw)

    c = httpx.Client(base_url=live_server.url, timeout=30)
    m = c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]
    monkeypatch.setattr(MapRepository, "put_keyframe", delete_then_put)
    r = upload(c, m, "kf-0", meta(0), jpeg())
    assert deleted == [204]
    assert r.status_code == 404, r.text
    folder = live_server.data_dir / "tenants" / "default" / "maps" / m
    assert not folder.exists(), sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))
    assert c.get(f"/v1/maps/{m}").status_code == 404


def test_a_map_refused_for_a_full_disk_leaves_no_folder(live_server_factory, tmpfs) -> None:  # type: ignore[no-untyped-def]
    """POST /v1/maps with room for one small file: 507, but the new map's state.json stayed in a folder of its own
    (no map.json: never listed, never swept), one more for every retry of the client: space leaked exactly when
    the disk is full."""
    import os

    disk = tmpfs("2m")
    srv = live_server_factory(data_dir=disk, min_free_bytes=0, embedded_workers=0)
    c = httpx.Client(base_url=srv.url, timeout=30)
    maps_dir = disk / "tenants" / "default" / "maps"
    fill = disk / "fill"
    for _ in range(3):
        st = os.statvfs(disk)
        fill.write_bytes(bytes(max(0, (st.f_bavail - 1) * st.f_frsize)))  # one block left
        r = c.post("/v1/maps", json={"name": "full"})
        fill.unlink()
        assert r.status_code == 507, r.text
    assert not maps_dir.exists() or not os.listdir(maps_dir), os.listdir(maps_dir)
    assert c.get("/v1/maps").json() == []
    assert c.post("/v1/maps", json={"name": "room"}).status_code == 201
    assert len(os.listdir(maps_dir)) == 1
