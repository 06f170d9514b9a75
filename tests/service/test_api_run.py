"""REST API over real HTTP during a real mapping run: the SSE stream, submaps, PLY downloads with
ETag / Range, trajectory updates (JSON and TUM), flush, delete; a failing job's error event."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest

from scarf_service.client import keyframe_parts
from scarf_service.datasets.loader import load_dataset
from scarf_service.geometry.se3 import pose_to_quat_t
from scarf_service.http.routes import events as sse_route
from scarf_service.io.trajectory import parse_tum
from tests.service.api_support import SMALL_MAP, assert_problem

PLY_PROPS = ["property float x", "property float y", "property float z", "property float nx", "property float ny",
             "property float nz", "property uchar red", "property uchar green", "property uchar blue",
             "property float confidence"]


class EventReader(threading.Thread):
    """Reads a map's text/event-stream in the background; ``events`` = [(event, data)]."""

    def __init__(self, url: str, headers: dict | None = None) -> None:
        super().__init__(daemon=True)
        self.url, self.headers = url, headers or {}
        self.events: list[tuple[str, dict]] = []
        self.content_type = ""
        self.connected = threading.Event()
        self.stop = threading.Event()

        self.client = httpx.Client(timeout=httpx.Timeout(5, read=60))

    def run(self) -> None:
        try:
            with self.client.stream("GET", self.url, headers=self.headers) as r:
                self.content_type = r.headers["content-type"]
                self.connected.set()
                event, data = "message", ""
                for line in r.iter_lines():
                    if self.stop.is_set():
                        return
                    if line.startswith("event:"):
                        event = line[6:].strip()
                    elif line.startswith("data:"):
                        data += line[5:].strip()
                    elif line == "" and data:
                        self.events.append((event, json.loads(data)))
                        event, data = "message", ""
        except (httpx.HTTPError, RuntimeError, OSError, ValueError):
            if not self.stop.is_set():
                raise

    def close(self) -> None:
        """Hang up (the server sees the disconnect and ends the stream)."""
        self.stop.set()
        self.join(10)  # the next keep-alive line ends the reading loop
        self.client.close()

    def wait_for(self, pred, timeout: float = 120) -> list[tuple[str, dict]]:  # type: ignore[no-untyped-def]
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            hits = [e for e in list(self.events) if pred(e)]
            if hits:
                return hits
            time.sleep(0.05)
        raise AssertionError(f"no such event within {timeout} s; got {[e[0] for e in self.events]}")


def read_ply(data: bytes) -> tuple[list[str], np.ndarray]:
    head, _, body = data.partition(b"end_header\n")
    lines = head.decode().splitlines()
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0", lines
    n = int(next(ln for ln in lines if ln.startswith("element vertex")).split()[-1])
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                   ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4")])
    assert len(body) == n * dt.itemsize
    return [ln for ln in lines if ln.startswith("property")], np.frombuffer(body, dt)


def check_download(c: httpx.Client, url: str) -> tuple[str, bytes]:
    """200 with ETag and Content-Length; If-None-Match -> 304; Range -> 206; past the end -> 416; HEAD -> the
    same ETag and Content-Length without the body."""
    r = c.get(url)
    assert r.status_code == 200, r.text[:300]
    etag = r.headers["etag"]
    assert int(r.headers["content-length"]) == len(r.content) > 0
    head = c.head(url)
    assert head.status_code == 200 and head.content == b"" and head.headers["etag"] == etag
    assert head.headers["content-length"] == r.headers["content-length"]
    assert c.head(url, headers={"If-None-Match": etag}).status_code == 304
    assert r.headers["accept-ranges"] == "bytes"
    props, pts = read_ply(r.content)
    assert props == PLY_PROPS and len(pts) > 100 and np.isfinite(pts["x"]).all()
    r304 = c.get(url, headers={"If-None-Match": etag})
    assert r304.status_code == 304 and r304.content == b"" and r304.headers["etag"] == etag
    assert c.get(url, headers={"If-None-Match": f'"other", {etag}'}).status_code == 304
    assert c.get(url, headers={"If-None-Match": '"other"'}).status_code == 200
    r206 = c.get(url, headers={"Range": "bytes=10-109"})
    assert r206.status_code == 206 and r206.content == r.content[10:110]
    assert r206.headers["content-range"] == f"bytes 10-109/{len(r.content)}"
    assert int(r206.headers["content-length"]) == 100
    tail = c.get(url, headers={"Range": "bytes=-50"})
    assert tail.status_code == 206 and tail.content == r.content[-50:]
    rest = c.get(url, headers={"Range": f"bytes={len(r.content) - 5}-"})
    assert rest.status_code == 206 and rest.content == r.content[-5:]
    stale = c.get(url, headers={"Range": "bytes=0-9", "If-Range": '"stale"'})
    assert stale.status_code == 200 and stale.content == r.content
    r416 = c.get(url, headers={"Range": f"bytes={len(r.content)}-"})
    assert_problem(r416, 416)
    assert r416.headers["content-range"] == f"bytes */{len(r.content)}"
    return etag, r.content


@pytest.fixture(autouse=True)
def fast_keepalive(monkeypatch: pytest.MonkeyPatch) -> None:
    """SSE keep-alive comments every 0.5 s instead of 15 s, so readers and servers stop without waiting."""
    monkeypatch.setattr(sse_route, "KEEPALIVE_S", 0.5)


@pytest.mark.slow  # a mapping run with live events
def test_mapping_run_over_http(live_server) -> None:  # type: ignore[no-untyped-def]
    ds = load_dataset("synthetic:room?frames=30&seed=1")
    c = httpx.Client(base_url=live_server.url, timeout=60)
    m = c.post("/v1/maps", json={"name": "run", "config": SMALL_MAP}).json()["map_id"]
    sse = EventReader(f"{live_server.url}/v1/maps/{m}/events")
    sse.start()
    assert sse.connected.wait(10) and sse.content_type.startswith("text/event-stream")
    first = sse.wait_for(lambda e: e[0] == "map", 10)[0]
    assert first[1]["map_id"] == m and "keyframes" in first[1]  # the status on connect

    frames = [ds.frame(i) for i in range(9)]
    for f in frames:
        r = c.put(f"/v1/maps/{m}/keyframes/{f.keyframe_id}", files=keyframe_parts(f))
        assert r.status_code == 201, r.text
    # batches of 4 with overlap 1: kf 0-3 and 3-6 are submaps; 6-8 waits for the flush
    r = c.post(f"/v1/maps/{m}/flush")
    assert r.status_code == 202 and r.json() == {"submap_ids": ["sm-000002"]}

    kf_events = sse.wait_for(lambda e: e[0] == "keyframe", 10)
    assert [e[1]["keyframe_id"] for e in kf_events] == [f.keyframe_id for f in frames]
    sse.wait_for(lambda e: e[0] == "submap" and e[1]["submap_id"] == "sm-000002" and e[1]["state"] == "done", 240)
    t_end = time.monotonic() + 240
    while not (st := c.get(f"/v1/maps/{m}").json())["idle"]:
        assert time.monotonic() < t_end, st
        time.sleep(0.2)
    assert st["submaps"] == {"total": 3, "pending": 0, "processing": 0, "done": 3, "failed": 0}
    assert st["keyframes"] == {"received": 9, "selected": 9} and st["map_version"] > 0
    kinds = [e[0] for e in sse.events]
    assert {"keyframe", "submap", "map"} <= set(kinds)
    assert kinds.index("submap") < len(kinds) - 1 - kinds[::-1].index("map")  # a map event after a submap
    assert any(e[0] == "submap" and e[1]["state"] == "processing" for e in sse.events)
    done_events = [e[1] for e in sse.events if e[0] == "submap" and e[1]["state"] == "done"]
    assert all(e["point_count"] > 0 for e in done_events)

    subs = c.get(f"/v1/maps/{m}/submaps").json()
    assert [s["submap_id"] for s in subs] == ["sm-000000", "sm-000001", "sm-000002"]
    for s in subs:
        assert {"submap_id", "keyframe_ids", "anchor_keyframe_id", "scale", "state", "point_count", "version",
                "timings", "error"} <= set(s)
        assert s["state"] == "done" and s["point_count"] > 0 and s["version"] >= 1 and s["error"] is None
        assert s["anchor_keyframe_id"] in s["keyframe_ids"] and s["timings"]
    assert subs[2]["keyframe_ids"] == [f.keyframe_id for f in frames[6:]]
    kf = c.get(f"/v1/maps/{m}/keyframes/{frames[3].keyframe_id}").json()
    assert kf["submap_ids"] == ["sm-000000"]

    sm_etag, _ = check_download(c, f"/v1/maps/{m}/submaps/sm-000000/points.ply")
    assert_problem(c.get(f"/v1/maps/{m}/submaps/sm-999999/points.ply"), 404)
    url = f"/v1/maps/{m}/map.ply?voxel_size=0.02&confidence_percentile=25"
    map_etag, map_bytes = check_download(c, url)
    assert c.get(f"/v1/maps/{m}/map.ply", params={"voxel_size": 0.05}).headers["etag"] != map_etag
    assert_problem(c.get(f"/v1/maps/{m}/map.ply", params={"voxel_size": -1}), 422, "voxel_size")
    assert_problem(c.get(f"/v1/maps/{m}/map.ply", params={"confidence_percentile": 100}), 422)

    # the trajectory: JSON and TUM, the uploaded poses
    tj = c.get(f"/v1/maps/{m}/trajectory").json()
    assert tj["trajectory_version"] == 0 and [p["keyframe_id"] for p in tj["poses"]] == [f.keyframe_id for f in frames]
    t0 = pose_to_quat_t(frames[0].T_world_cam)[1]
    np.testing.assert_allclose(tj["poses"][0]["position"], t0, atol=1e-9)
    tum = c.get(f"/v1/maps/{m}/trajectory", headers={"Accept": "text/plain"})
    assert tum.headers["content-type"].startswith("text/plain")
    stamps, T = parse_tum(tum.text)
    np.testing.assert_allclose(stamps, [f.timestamp for f in frames], atol=1e-6)
    np.testing.assert_allclose(T[4], frames[4].T_world_cam, atol=1e-6)

    # a corrected trajectory (JSON): 202, the version; the same again: the same version
    moved = [{"keyframe_id": f.keyframe_id, "position": (pose_to_quat_t(f.T_world_cam)[1] + [0, 0, 0.1]).tolist(),
              "orientation_xyzw": pose_to_quat_t(f.T_world_cam)[0].tolist()} for f in frames]
    body = {"poses": moved, "loop_closures": [{"a": frames[0].keyframe_id, "b": frames[8].keyframe_id}]}
    r = c.put(f"/v1/maps/{m}/trajectory", json=body)
    assert r.status_code == 202 and r.json() == {"trajectory_version": 1}
    assert c.put(f"/v1/maps/{m}/trajectory", json=body).json() == {"trajectory_version": 1}
    sse.wait_for(lambda e: e[0] == "trajectory" and e[1]["trajectory_version"] == 1, 10)
    tj = c.get(f"/v1/maps/{m}/trajectory").json()
    np.testing.assert_allclose(tj["poses"][2]["position"], moved[2]["position"], atol=1e-9)
    # all or nothing: unknown keyframes are named, nothing changes
    bad = {"poses": [*moved[:2], {**moved[0], "keyframe_id": "ghost-1"}],
           "loop_closures": [{"a": "ghost-2", "b": frames[0].keyframe_id}]}
    assert_problem(c.put(f"/v1/maps/{m}/trajectory", json=bad), 422, "ghost-1", "ghost-2")
    assert_problem(c.put(f"/v1/maps/{m}/trajectory", json={"poses": [{**moved[0], "orientation_xyzw": [0, 0, 0, 2]}]}),
                   422, "orientation_xyzw")
    assert_problem(c.put(f"/v1/maps/{m}/trajectory", content=b"{", headers={"content-type": "application/json"}),
                   422, "JSON")
    # TUM text matched by timestamp (within 1 ms)
    lines = [f"{f.timestamp + 0.0004:.6f} " + " ".join(f"{v:.9g}" for v in (*pose_to_quat_t(f.T_world_cam)[1],
                                                                           *pose_to_quat_t(f.T_world_cam)[0]))
             for f in frames]
    r = c.put(f"/v1/maps/{m}/trajectory", content="\n".join(lines).encode(), headers={"content-type": "text/plain"})
    assert r.status_code == 202 and r.json() == {"trajectory_version": 2}
    np.testing.assert_allclose(c.get(f"/v1/maps/{m}/trajectory").json()["poses"][2]["position"],
                               pose_to_quat_t(frames[2].T_world_cam)[1], atol=1e-6)
    off = f"{frames[-1].timestamp + 100:.6f} 0 0 0 0 0 0 1"
    assert_problem(c.put(f"/v1/maps/{m}/trajectory", content=off.encode(), headers={"content-type": "text/plain"}),
                   422, "1 ms")
    t_end = time.monotonic() + 240
    while not (st := c.get(f"/v1/maps/{m}").json())["idle"]:
        assert time.monotonic() < t_end, st
        time.sleep(0.2)
    assert st["trajectory_version"] == 2
    assert c.get(url).headers["etag"] != map_etag  # the fused map changed with the poses
    assert c.get(f"/v1/maps/{m}/submaps/sm-000000/points.ply", headers={"If-None-Match": sm_etag}).status_code == 200

    sse.close()
    r = c.delete(f"/v1/maps/{m}")
    assert r.status_code == 204
    assert not (live_server.data_dir / "tenants" / "default" / "maps" / m).exists()
    for path in ("", "/submaps", "/trajectory", "/map.ply", "/events", "/submaps/sm-000000/points.ply"):
        assert_problem(c.get(f"/v1/maps/{m}{path}"), 404)
    assert len(map_bytes) > 0


def test_failing_job_error_event(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    """da3 without weights fails for good: the submap is failed, the map shows the error, an error event."""
    srv = live_server_factory(job_retries=0)
    ds = load_dataset("synthetic:room?frames=4&seed=2")
    c = httpx.Client(base_url=srv.url, timeout=60)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 2, "depth_source": "da3"}}).json()["map_id"]
    sse = EventReader(f"{srv.url}/v1/maps/{m}/events")
    sse.start()
    assert sse.connected.wait(10)
    for i in range(2):
        assert c.put(f"/v1/maps/{m}/keyframes/{ds.frame(i).keyframe_id}",
                     files=keyframe_parts(ds.frame(i))).status_code == 201
    err = sse.wait_for(lambda e: e[0] == "error", 120)[0][1]
    assert err["submap_id"] == "sm-000000" and err["error"]
    t_end = time.monotonic() + 60
    while not (st := c.get(f"/v1/maps/{m}").json())["idle"]:
        assert time.monotonic() < t_end, st
        time.sleep(0.1)
    assert st["submaps"]["failed"] == 1 and st["last_error"]
    sub = c.get(f"/v1/maps/{m}/submaps").json()[0]
    assert sub["state"] == "failed" and sub["error"]
    assert_problem(c.get(f"/v1/maps/{m}/submaps/sm-000000/points.ply"), 404, "failed")
    sse.close()
