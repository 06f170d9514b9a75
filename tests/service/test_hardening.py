"""Issue 14's defects, each reproduced first: corrupt and absurd input refused up front, keyframes of failed
submaps replaceable, corrections never dropped, bounded JSON, a worker that survives anything, transient
failures retried, periodic reconciliation, honest readiness, fail-fast without Redis, leftovers swept,
pagination and tenant limits, secrets never echoed. Real uvicorn servers on loopback, real files, real Redis."""

from __future__ import annotations

import json
import os
import struct
import time
import uuid
import zlib
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pytest

from scarf_service.compose import Components
from scarf_service.config import load_settings, parse_api_keys
from scarf_service.engine.global_map import GlobalMapAssembler, PointCloud
from scarf_service.errors import ConfigError
from scarf_service.jobs.executor import JobExecutor, wait_until
from scarf_service.jobs.job import Job
from scarf_service.jobs.queue import EmbeddedQueue
from scarf_service.jobs.reconcile import STALL_GRACE_S, Reconciler, reconcile
from scarf_service.storage.local import LocalStorage
from tests.conftest import LiveServer, free_port
from tests.service.api_support import SMALL_MAP, assert_problem, depth_png, jpeg, meta, npy, png, upload


def wait_for(pred: Callable[[], bool], timeout: float = 60.0) -> bool:
    return wait_until(pred, timeout, 0.1)


def corrupt_idat(data: bytes) -> bytes:
    """A PNG whose image data is not a valid zlib stream but whose chunk CRCs all match (structurally sound,
    undecodable): it passes the upload check and fails in processing."""
    out = bytearray(data)
    i = 8
    while i < len(out):
        length = int.from_bytes(out[i:i + 4], "big")
        if out[i + 4:i + 8] == b"IDAT":
            out[i + 8:i + 8 + length] = bytes(length)  # zeros: an invalid deflate block header
            out[i + 8 + length:i + 12 + length] = struct.pack(">I", zlib.crc32(out[i + 4:i + 8 + length]))
            return bytes(out)
        i += 12 + length
    raise AssertionError("no IDAT")


@pytest.fixture
def api(live_server) -> tuple[httpx.Client, str]:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    return c, c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]


def kf_count(c: httpx.Client, m: str) -> int:
    return int(c.get(f"/v1/maps/{m}").json()["keyframes"]["received"])


# -- defect 2: corrupt images, and the repair of a keyframe whose submap failed -----------------------------------
def test_corrupt_images_are_refused_before_storing(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    m = c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]
    good_jpeg, good_png = jpeg(), png()
    flipped = bytearray(good_png)
    flipped[60] ^= 0xFF  # a byte inside the first chunk after IHDR: its CRC no longer matches
    bad = {"jpeg-first-300-bytes": (good_jpeg[:300], "image/jpeg"),
           "jpeg-without-end": (good_jpeg[:-2], "image/jpeg"),
           "jpeg-half": (good_jpeg[:len(good_jpeg) // 2], "image/jpeg"),
           "png-header-only": (good_png[:33], "image/png"),
           "png-half": (good_png[:len(good_png) // 2], "image/png"),
           "png-crc": (bytes(flipped), "image/png")}
    for i, (name, (data, ctype)) in enumerate(bad.items()):
        r = upload(c, m, f"kf-{name}", meta(i), data, image_type=ctype)
        assert r.status_code in (415, 422), (name, r.status_code, r.text)
        assert_problem(r, r.status_code)
        assert c.get(f"/v1/maps/{m}/keyframes/kf-{name}").status_code == 404
    assert kf_count(c, m) == 0
    assert upload(c, m, "kf-good", meta(0), good_jpeg).status_code == 201


def test_keyframe_of_a_failed_submap_is_replaced_with_if_match(live_server) -> None:  # type: ignore[no-untyped-def]
    """An image that is structurally sound but undecodable fails its submap for good; the client replaces it
    (If-Match: the ETag of GET keyframe) and the submap is retried and done."""
    c = httpx.Client(base_url=live_server.url)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 3, "overlap": 1}}).json()["map_id"]
    d = ("depth.png", depth_png(), "image/png")
    ids = [f"kf-{i}" for i in range(3)]
    for i, kf in enumerate(ids):
        image = corrupt_idat(png(seed=i)) if i == 1 else png(seed=i)
        assert upload(c, m, kf, meta(i), image, image_type="image/png", depth=d).status_code == 201
    c.post(f"/v1/maps/{m}/flush")
    assert wait_for(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "failed", 120)
    sub = c.get(f"/v1/maps/{m}/submaps").json()[0]
    assert sub["failure"] == "permanent" and "decode" in sub["error"]
    # the plain re-upload is refused (other content), a wrong ETag too
    fixed = png(seed=1)
    assert_problem(upload(c, m, "kf-1", meta(1), fixed, image_type="image/png", depth=d), 409, "If-Match")
    etag = c.get(f"/v1/maps/{m}/keyframes/kf-1").headers["etag"]
    files = {"meta": ("meta.json", json.dumps(meta(1)).encode(), "application/json"),
             "image": ("image", fixed, "image/png"), "depth": d}
    assert_problem(c.put(f"/v1/maps/{m}/keyframes/kf-1", files=files, headers={"If-Match": '"nope"'}), 412)
    r = c.put(f"/v1/maps/{m}/keyframes/kf-1", files=files, headers={"If-Match": etag})
    assert r.status_code == 200, r.text
    assert c.get(f"/v1/maps/{m}/keyframes/kf-1").headers["etag"] != etag
    # a repeat of the replacement is a no-op
    assert c.put(f"/v1/maps/{m}/keyframes/kf-1", files=files, headers={"If-Match": etag}).status_code == 200
    assert wait_for(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "done", 120)
    assert kf_count(c, m) == 3  # replaced, not counted again
    assert c.get(f"/v1/maps/{m}/map.ply").status_code == 200
    # a keyframe of a done submap cannot be replaced
    etag0 = c.get(f"/v1/maps/{m}/keyframes/kf-0").headers["etag"]
    files0 = {**files, "meta": ("meta.json", json.dumps(meta(0)).encode(), "application/json"),
              "image": ("image", png(seed=9), "image/png")}
    assert_problem(c.put(f"/v1/maps/{m}/keyframes/kf-0", files=files0, headers={"If-Match": etag0}), 409, "did not")


# -- defect 3: absurd intrinsics; a corrupt stored submap never breaks the map ------------------------------------
def test_absurd_intrinsics_are_refused(api) -> None:  # type: ignore[no-untyped-def]
    c, m = api
    for cam in ({"fx": 1e-300, "fy": 1e-300}, {"fx": 1e9, "fy": 1e9}, {"fx": 50.0, "fy": 1e-6},
                {"cx": 1e6}, {"cy": -500.0}):
        md = meta(0)
        md["camera"].update(cam)
        assert_problem(upload(c, m, "kf-x", md, jpeg()), 422, "camera")
    assert kf_count(c, m) == 0
    md = meta(0)
    md["camera"].update({"fx": 20.0, "fy": 20.0})  # a wide (116 deg) but real lens
    assert upload(c, m, "kf-wide", md, jpeg()).status_code == 201


def test_global_map_leaves_out_corrupt_points() -> None:
    rng = np.random.default_rng(0)
    good = PointCloud(rng.normal(size=(500, 3)).astype(np.float32), np.zeros((500, 3), np.uint8),
                      np.ones(500, np.float32))
    bad_pts = rng.normal(size=(300, 3)).astype(np.float32)
    bad_pts[:100] *= 3e38  # what fx = 1e-300 made of a submap
    bad_pts[100:110] = np.nan
    bad = PointCloud(bad_pts, np.zeros((300, 3), np.uint8), np.ones(300, np.float32))
    asm = GlobalMapAssembler()
    cloud = asm.assemble({"a": good, "b": bad}, {"a": np.eye(4), "b": np.eye(4)}, {"a": 1.0, "b": 1e30},
                         voxel_size=0.02, confidence_percentile=0.0)
    assert np.isfinite(cloud.points).all() and len(cloud) > 0
    assert asm.stats.dropped == {"b": 300}  # scale 1e30 puts every point of b beyond the world bound
    cloud = asm.assemble({"a": good, "b": bad}, {"a": np.eye(4), "b": np.eye(4)}, {"a": 1.0, "b": 1.0},
                         voxel_size=0.02, confidence_percentile=0.0)
    assert asm.stats.dropped == {"b": 110} and np.abs(cloud.points).max() < 10


# -- defect 4: corrections are never dropped ----------------------------------------------------------------------
def test_an_earlier_correction_sent_again_is_a_new_version(api) -> None:  # type: ignore[no-untyped-def]
    c, m = api
    for i in range(2):
        assert upload(c, m, f"kf-{i}", meta(i), jpeg(seed=i)).status_code == 201

    def update(x: float) -> dict:
        return {"poses": [{"keyframe_id": "kf-0", "position": [x, 0.0, 0.0], "orientation_xyzw": [0, 0, 0, 1]}]}

    def put(x: float) -> int:
        r = c.put(f"/v1/maps/{m}/trajectory", json=update(x))
        assert r.status_code == 202, r.text
        return int(r.json()["trajectory_version"])

    assert [put(1.0), put(1.0)] == [1, 1]  # a re-send of the latest is collapsed
    assert [put(2.0), put(1.0)] == [2, 3]  # A after B is a new correction
    poses = {p["keyframe_id"]: p for p in c.get(f"/v1/maps/{m}/trajectory").json()["poses"]}
    assert poses["kf-0"]["position"][0] == pytest.approx(1.0)


# -- defect 5: decoder failures are 4xx, nothing stored -----------------------------------------------------------
def test_hostile_json_and_truncated_confidence_are_4xx(api) -> None:  # type: ignore[no-untyped-def]
    c, m = api
    huge_int = '{"timestamp": ' + "9" * 5000 + "}"
    deep = "[" * 10000 + "]" * 10000
    for body in (huge_int, deep, '{"a":' * 100 + "1" + "}" * 100):
        assert_problem(upload(c, m, "kf-j", body, jpeg()), 422, "meta")
        for ctype in ("application/json",):
            r = c.put(f"/v1/maps/{m}/trajectory", content=body.encode(), headers={"content-type": ctype})
            assert_problem(r, 422, "body")
    conf = npy(np.ones((48, 64), np.float32))
    conf_png = png(64, 48)
    for name, data, ctype in (("npy", conf[:len(conf) // 2], "application/octet-stream"),
                              ("png", conf_png[:len(conf_png) - 20], "image/png")):
        r = upload(c, m, f"kf-c-{name}", meta(0), jpeg(), confidence=("c", data, ctype))
        assert r.status_code in (413, 415, 422), (name, r.status_code, r.text)
        assert_problem(r, r.status_code, "confidence")
    assert kf_count(c, m) == 0
    r = c.post("/v1/maps", content=deep.encode(), headers={"content-type": "application/json"})
    assert r.status_code in (400, 422)  # FastAPI's own body parser: a problem, not a 500
    assert_problem(r, r.status_code)
    assert c.get("/v1/maps", params={"include": "config"}).json() == [c.get(f"/v1/maps/{m}").json()]


# -- defect 6: implausible timestamps ------------------------------------------------------------------------------
def test_implausible_timestamps_are_refused(api) -> None:  # type: ignore[no-untyped-def]
    c, m = api
    for ts in (1e308, 1.7e18, 1.7e12, -1.0):
        assert_problem(upload(c, m, "kf-t", meta(0, timestamp=ts), jpeg()), 422, "timestamp")
    assert upload(c, m, "kf-a", meta(0, timestamp=1.7e9), jpeg()).status_code == 201
    r = upload(c, m, "kf-b", meta(1, timestamp=1.6e9), jpeg(seed=1))  # earlier: not selected, the way out said
    assert r.status_code == 201 and not r.json()["selected"] and "new session" in r.json()["reason"]


# -- defects 1 and 8: a worker survives anything; transient failures are retried when the cause is gone -----------
def test_embedded_worker_survives_a_failing_failure_handler() -> None:
    """The handler fails; recording the failure fails twice (a full disk); the worker thread lives on, the job
    runs again until its failure is recorded, and later jobs still run."""
    q = EmbeddedQueue(workers=1, retries=1, backoff_s=0.01)
    recorded: list[str] = []
    handler_calls: list[str] = []
    record_failures = [2]

    def handler(job: Job) -> None:
        handler_calls.append(job.job_id)
        if job.payload.get("fail"):
            raise ValueError("bad job")

    def on_failure(job: Job, exc: BaseException) -> None:
        if record_failures[0] > 0:
            record_failures[0] -= 1
            raise OSError(28, "No space left on device")
        recorded.append(job.job_id)

    q.start(handler, on_failure)
    try:
        bad = Job(kind="depth", tenant="t", map_id="m", payload={"fail": True})
        q.enqueue(bad)
        assert q.join(timeout=30)
        assert recorded == [bad.job_id] and handler_calls.count(bad.job_id) == 4  # 2 attempts + 2 unrecorded
        assert q.live_workers() == 1
        good = Job(kind="depth", tenant="t", map_id="m")
        q.enqueue(good)
        assert q.join(timeout=10) and handler_calls[-1] == good.job_id
    finally:
        q.stop()


def test_executor_never_raises() -> None:
    class Log:
        def started(self, job: Job) -> None: ...

        def ended(self, job: Job, outcome: str, seconds: float, finished: bool) -> None: ...

    def boom(job: Job) -> None:
        raise RuntimeError("job")

    def boom2(job: Job, exc: BaseException) -> None:
        raise RuntimeError("record")

    ex = JobExecutor(boom, boom2, Log(), retries=0, backoff_s=0.0)  # type: ignore[arg-type]
    assert ex.run_once(Job(kind="submap", tenant="t", map_id="m"), can_retry=False) is False


@pytest.fixture
def small_disk(tmpfs) -> Path:  # type: ignore[no-untyped-def]
    """A real 8 MiB filesystem (tmpfs; needs root)."""
    return tmpfs("8m")  # type: ignore[no-any-return]


def fill(mnt: Path, leave: int) -> Path:
    filler = mnt / "filler"
    st = os.statvfs(mnt)
    with open(filler, "ab") as f:
        f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
    return filler


def held_submap(srv: LiveServer) -> tuple[httpx.Client, str, Components]:
    """A map with one flushed 3-keyframe submap whose processing is held (the embedded workers stopped; start
    them again with ``compose.start_workers``). Returns (client, map id, the server's object graph)."""
    c = httpx.Client(base_url=srv.url)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 3, "overlap": 1}}).json()["map_id"]
    d = ("depth.png", depth_png(), "image/png")
    parts: Components = srv.app.state.components  # type: ignore[attr-defined]
    parts.queue.stop()
    for i in range(3):
        assert upload(c, m, f"kf-{i}", meta(i), png(seed=i), image_type="image/png", depth=d).status_code == 201
    c.post(f"/v1/maps/{m}/flush")
    return c, m, parts


def test_full_disk_during_processing_recovers_when_space_returns(live_server_factory, small_disk: Path
                                                                 ) -> None:
    """Keyframes accepted; the disk fills before their submaps are built, so the jobs fail (ENOSPC) and so does
    recording it. Once space is freed, without a restart: the worker still runs, the submaps end `done`."""
    srv = live_server_factory(data_dir=small_disk / "data", min_free_bytes=0, job_retries=1,
                              reconcile_interval_s=0.5)
    c, m, parts = held_submap(srv)
    filler = fill(small_disk, 0)
    from scarf_service.compose import start_workers

    start_workers(parts)
    assert wait_for(lambda: (parts.queue.running() == 0 and parts.queue.pending() > 0) or
                    c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "failed", 60)
    time.sleep(3.0)  # jobs fail and cannot record it while the disk is full
    assert parts.queue.live_workers() == 1
    assert_problem(c.get("/readyz"), 503, "storage")
    filler.unlink()
    assert wait_for(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "done", 150), \
        c.get(f"/v1/maps/{m}/submaps").json()
    assert c.get("/readyz").status_code == 200
    assert c.get(f"/v1/maps/{m}/map.ply").status_code == 200


def test_transient_failure_is_retried_by_reconciliation_and_on_request(live_server_factory, small_disk: Path
                                                                        ) -> None:
    """A submap failed by ENOSPC (its state could be written) is `failed` / transient; with space back, the
    periodic pass retries it. A permanent failure waits for POST .../retry."""
    srv = live_server_factory(data_dir=small_disk / "data", min_free_bytes=0, job_retries=0,
                              reconcile_interval_s=0)
    c, m, parts = held_submap(srv)
    state_bytes = (srv.data_dir / "tenants" / "default" / "maps" / m / "state.json").stat().st_size
    # room for the state (twice: temp file and rename), not for the depth prediction (~40 kB)
    filler = fill(small_disk, 2 * state_bytes + 8192)
    from scarf_service.compose import start_workers

    start_workers(parts)
    assert wait_for(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "failed", 60), \
        (state_bytes, c.get(f"/v1/maps/{m}/submaps").json())
    sub = c.get(f"/v1/maps/{m}/submaps").json()[0]
    assert sub["failure"] == "transient" and "full" in sub["error"], sub
    assert c.post(f"/v1/maps/{m}/reconcile").json() == {}  # still full: nothing retried
    assert c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "failed"
    filler.unlink()
    assert c.post(f"/v1/maps/{m}/reconcile").json().get("retried") == 1
    assert wait_for(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "done", 120)
    assert_problem(c.post(f"/v1/maps/{m}/submaps/sm-000000/retry"), 409, "only a failed")
    assert_problem(c.post(f"/v1/maps/{m}/submaps/sm-999/retry"), 404)


@pytest.mark.slow  # a submap fails, then is processed again
def test_retry_endpoint_requeues_a_permanent_failure(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 3, "overlap": 1}}).json()["map_id"]
    d = ("depth.png", depth_png(), "image/png")
    for i in range(3):
        image = corrupt_idat(png(seed=i)) if i == 0 else png(seed=i)
        assert upload(c, m, f"kf-{i}", meta(i), image, image_type="image/png", depth=d).status_code == 201
    c.post(f"/v1/maps/{m}/flush")
    assert wait_for(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "failed", 120)
    r = c.post(f"/v1/maps/{m}/submaps/sm-000000/retry")
    assert r.status_code == 202 and r.json()["state"] == "pending" and r.json()["error"] is None
    assert wait_for(lambda: c.get(f"/v1/maps/{m}/submaps").json()[0]["state"] == "failed", 120)  # same input


# -- defect 7: a lost queue; stalled work reported and re-enqueued while the processes run -------------------------
@pytest.mark.slow  # waits for a periodic reconciliation pass
@pytest.mark.redis
def test_lost_redis_data_is_reconciled_periodically(tmp_path: Path, redis_url: str) -> None:
    from scarf_service.client import keyframe_parts
    from scarf_service.compose import build
    from scarf_service.datasets.loader import load_dataset
    from scarf_service.jobs.redis_queue import RedisQueue
    from scarf_service.schemas import KeyframeMeta

    settings = load_settings(data_dir=tmp_path / "data", redis_url=redis_url, api_keys=None, api_keys_file=None)
    queue = RedisQueue(redis_url, namespace=f"test-{uuid.uuid4().hex[:8]}", retries=0)
    parts = build(settings, queue=queue)
    svc = parts.service
    try:
        m = svc.create_map("default", None, SMALL_MAP).map_id
        ds = load_dataset("synthetic:room?frames=6&seed=1")
        for i in range(5):
            p = keyframe_parts(ds.frame(i), jpeg=False)
            km = KeyframeMeta.model_validate(json.loads(p["meta"][1]))
            svc.add_keyframe("default", m, ds.frame(i).keyframe_id, km,
                             p["image"][1], p["depth"][1])
        assert svc.status("default", m).jobs.queued.get("depth") == 1
        queue.clear()  # Redis lost its data; the API and (absent) workers keep running
        assert svc.status("default", m).jobs.queued == {}
        time.sleep(STALL_GRACE_S + 0.2)
        assert svc.status("default", m).stalled_submaps == ["sm-000000"]
        rec = Reconciler(parts.repo, queue, interval_s=0.2)
        rec.passes = 1  # a periodic pass (the start-up one ran when the process started)
        rec.run_pass()
        assert rec.last is not None and rec.last.counts.get("stalled") == 1
        assert svc.status("default", m).jobs.queued.get("depth") == 1 and not svc.status("default", m).stalled_submaps
    finally:
        queue.clear()


# -- defect 9: readiness that means it --------------------------------------------------------------------------
def test_readiness_checks_space_weights_and_workers(live_server_factory, tmp_path: Path) -> None:
    srv = live_server_factory(da3_weights=tmp_path / "nonexistent")
    body = assert_problem(httpx.get(f"{srv.url}/readyz"), 503, "da3_weights")
    assert body["checks"]["storage"] == "ok"
    srv = live_server_factory(min_free_bytes=2**62)
    assert_problem(httpx.get(f"{srv.url}/readyz"), 503, "storage", "SCARF_MIN_FREE_BYTES")
    c = httpx.Client(base_url=srv.url)
    assert_problem(c.post("/v1/maps", json={}), 507, "nearly full")
    weights = tmp_path / "w"
    weights.mkdir()
    (weights / "config.json").write_text("{}")
    (weights / "model.safetensors").write_bytes(b"")
    assert httpx.get(f"{live_server_factory(da3_weights=weights).url}/readyz").status_code == 200


@pytest.mark.redis
def test_distributed_readiness_needs_a_live_worker(live_server_factory, redis_url: str) -> None:
    srv = live_server_factory(redis_url=redis_url, worker_stale_s=0.001)
    assert_problem(httpx.get(f"{srv.url}/readyz"), 503, "workers", "scarf worker")


# -- defect 10: Redis down is a fast 503 ---------------------------------------------------------------------------
def test_redis_down_is_a_fast_503(live_server_factory) -> None:
    srv = live_server_factory(redis_url=f"redis://127.0.0.1:{free_port()}/0")
    c = httpx.Client(base_url=srv.url, timeout=30)
    t0 = time.monotonic()
    r = c.post("/v1/maps", json={})
    assert time.monotonic() - t0 < 6.0
    assert_problem(r, 503, "unreachable")
    assert int(r.headers["retry-after"]) > 0
    assert_problem(c.get("/readyz"), 503, "queue")


# -- defect 11: leftovers of killed writes ---------------------------------------------------------------------
def test_reconciliation_sweeps_old_temporaries(tmp_path: Path) -> None:
    storage = LocalStorage(tmp_path / "data")
    storage.put_bytes("tenants/t/maps/m/state.json", b"{}")
    folder = tmp_path / "data" / "tenants" / "t" / "maps" / "m"
    old, young = folder / ".tmp-state.json-aaaa", folder / ".tmp-meta.json-bbbb"
    trash = folder / ".deleted-keyframes-1-2"
    for p in (old, young):
        p.write_bytes(b"partial")
    trash.mkdir()
    (trash / "x").write_bytes(b"x")
    past = time.time() - 3600
    for p in (old, trash):
        os.utime(p, (past, past))
    assert storage.sweep_leftovers(600) == 2
    assert not old.exists() and not trash.exists() and young.exists()
    assert (folder / "state.json").exists()
    from scarf_service.compose import build

    settings = load_settings(data_dir=tmp_path / "data", redis_url=None, api_keys=None, api_keys_file=None)
    parts = build(settings)
    os.utime(young, (past, past))
    assert reconcile(parts.repo, parts.queue)["leftovers"] == 1 and not young.exists()


# -- defect 12: pagination and tenant limits -------------------------------------------------------------------
def test_map_list_is_paginated(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    made = [c.post("/v1/maps", json={"name": f"m{i}"}).json()["map_id"] for i in range(5)]
    seen: list[str] = []
    url: str | None = "/v1/maps?limit=2"
    pages = 0
    while url:
        r = c.get(url)
        assert r.status_code == 200
        seen += [x["map_id"] for x in r.json()]
        pages += 1
        link = r.headers.get("link")
        url = link.split(";")[0].strip("<>") if link else None
        assert (link is None) == ("x-next-cursor" not in r.headers)
    assert seen == made and pages == 3
    assert [x["map_id"] for x in c.get("/v1/maps").json()] == made
    assert_problem(c.get("/v1/maps?cursor=garbage"), 422, "cursor")
    assert_problem(c.get("/v1/maps?limit=0"), 422)


def test_tenant_limits(live_server_factory) -> None:
    srv = live_server_factory(tenant_max_maps=2, tenant_max_keyframes=2)
    c = httpx.Client(base_url=srv.url)
    m = c.post("/v1/maps", json={}).json()["map_id"]
    assert c.post("/v1/maps", json={}).status_code == 201
    assert_problem(c.post("/v1/maps", json={}), 429, "SCARF_TENANT_MAX_MAPS")
    for i in range(2):
        assert upload(c, m, f"kf-{i}", meta(i), jpeg(seed=i)).status_code == 201
    assert upload(c, m, "kf-0", meta(0), jpeg(seed=0)).status_code == 200  # a re-send is not a new keyframe
    assert_problem(upload(c, m, "kf-2", meta(2), jpeg(seed=2)), 429, "SCARF_TENANT_MAX_KEYFRAMES")
    c.delete(f"/v1/maps/{c.get('/v1/maps').json()[1]['map_id']}")
    assert c.post("/v1/maps", json={}).status_code == 201
    srv = live_server_factory(tenant_max_bytes=5000)
    c = httpx.Client(base_url=srv.url)
    m = c.post("/v1/maps", json={}).json()["map_id"]
    assert_problem(upload(c, m, "kf-big", meta(0), png(seed=1), image_type="image/png"), 507,
                   "SCARF_TENANT_MAX_BYTES")


# -- defect 13: secrets -----------------------------------------------------------------------------------------
def test_api_keys_are_never_echoed_and_never_shared() -> None:
    secret = "sk-live-0123456789abcdef"
    for text in (secret, f"ops:abc,{secret}", f"ops:{secret},lab:{secret}"):
        with pytest.raises(ConfigError) as e:
            load_settings(api_keys=text, data_dir="/tmp/x")
        assert secret not in str(e.value)
    assert parse_api_keys("ops:k1, lab:k2,ops:k1") == {"k1": "ops", "k2": "lab"}
    assert secret not in repr(load_settings(api_keys=f"ops:{secret}", data_dir="/tmp/x"))


def test_api_keys_file_may_not_give_a_key_to_another_tenant(tmp_path: Path) -> None:
    f = tmp_path / "keys"
    f.write_text("# fleet\nlab:shared-key\n")
    s = load_settings(api_keys="ops:shared-key", api_keys_file=f, data_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="one tenant"):
        s.tenant_keys()


# -- load: the submap cache is bounded in bytes, so a long run's memory levels off ------------------------------
def test_submap_cache_is_bounded_in_bytes(tmp_path: Path) -> None:
    from scarf_service.engine.types import Submap
    from scarf_service.jobs.reads import SubmapCache, submap_nbytes
    from scarf_service.jobs.submaps import put_submap
    from scarf_service.storage.repository import MapRepository

    repo = MapRepository(LocalStorage(tmp_path / "data"))
    n_pts, n, h, w = 20_000, 2, 30, 40
    for i in range(6):
        put_submap(repo, "t", "m", Submap(
            submap_id=f"sm-{i}", keyframe_ids=["a", "b"], anchor_keyframe_id="a", T_world_anchor=np.eye(4),
            points=np.zeros((n_pts, 3), np.float32), colors=np.zeros((n_pts, 3), np.uint8),
            confidence=np.ones(n_pts, np.float32), pixel_index=np.zeros((n, h, w), np.int32),
            depth=np.ones((n, h, w), np.float32), depth_confidence=np.ones((n, h, w), np.float32),
            K=np.stack([np.eye(3)] * n), T_world_cam=np.stack([np.eye(4)] * n), frame_scales=np.ones(n)))
    one = submap_nbytes(repo_submap := SubmapCache().get(repo, "t", "m", "sm-0", 1))
    assert one > n_pts * 19 and repo_submap.submap_id == "sm-0"
    cache = SubmapCache(capacity=64, max_bytes=int(2.5 * one))
    for i in range(6):
        assert cache.get(repo, "t", "m", f"sm-{i}", 1).submap_id == f"sm-{i}"
        assert cache.nbytes <= cache.max_bytes
    assert cache.nbytes == 2 * one  # the two most recent
    assert cache.get(repo, "t", "m", "sm-5", 1) is cache.get(repo, "t", "m", "sm-5", 1)  # a hit
