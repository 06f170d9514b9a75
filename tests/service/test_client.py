"""The Python client: retries (connection errors, 429/503 with Retry-After, 5xx only where idempotent), the event
stream with Last-Event-ID, typed results, map listing and deletion, submap downloads; against real servers on
loopback (scarf itself, or a small scripted HTTP server where a failure must be staged)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, ClassVar

import httpx
import pytest

from scarf_service.client import ApiError, Event, RetryPolicy, ScarfClient, keyframe_parts, parse_sse
from scarf_service.datasets.loader import load_dataset
from scarf_service.schemas import MapStatus, SubmapOut, Trajectory
from tests.conftest import free_port
from tests.service.api_support import SMALL_MAP

FAST = RetryPolicy(attempts=4, throttle_attempts=5, backoff=0.01, max_backoff=0.05)
SOURCE = "synthetic:room?frames=8&seed=1&width=96&height=72"


class _Scripted(BaseHTTPRequestHandler):
    """Answers each request with the next (status, headers) of ``script`` (then 200 with a MapStatus-like body);
    records (method, path) of every request."""

    script: ClassVar[list[tuple[int, dict[str, str]]]] = []
    seen: ClassVar[list[tuple[str, str]]] = []

    def _answer(self) -> None:
        self.rfile.read(int(self.headers.get("Content-Length", "0")))
        self.seen.append((self.command, self.path))
        status, headers = self.script.pop(0) if self.script else (200, {})
        body = json.dumps({"detail": "scripted"} if status >= 400 else
                          {"map_id": "m-000000000001", "trajectory_version": 3, "keyframe_id": "kf-0",
                           "selected": True, "reason": "first"}).encode()
        self.send_response(status)
        for k, v in headers.items():
            self.send_header(k, v)
        self.send_header("Content-Type", "application/problem+json" if status >= 400 else "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_GET = do_PUT = do_POST = do_DELETE = _answer

    def log_message(self, format: str, *args: Any) -> None:
        pass


def _serve(port: int = 0) -> tuple[ThreadingHTTPServer, threading.Thread]:
    httpd = ThreadingHTTPServer(("127.0.0.1", port), _Scripted)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    return httpd, th


@pytest.fixture
def scripted() -> Iterator[str]:
    _Scripted.script, _Scripted.seen = [], []
    httpd, th = _serve()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()
    th.join(5)


def test_5xx_is_retried_for_idempotent_requests_only(scripted: str) -> None:
    retries: list[str] = []
    c = ScarfClient(scripted, retry=FAST, on_retry=lambda why, s: retries.append(why), seed=0)
    _Scripted.script = [(500, {}), (502, {})]
    assert c.map_status("m-000000000001")["map_id"] == "m-000000000001"  # GET: retried twice
    assert retries == ["500", "502"] and len(_Scripted.seen) == 3

    _Scripted.script = [(500, {})]
    with pytest.raises(ApiError) as e:  # POST /v1/maps is not idempotent: a 500 is final
        c.create_map("x")
    assert e.value.status_code == 500 and _Scripted.seen[-1][0] == "POST"

    _Scripted.script = [(500, {})]
    with pytest.raises(ApiError):  # a trajectory update bumps the version each time: not retried after a 500
        c.put_trajectory("m-000000000001", {})
    frame = load_dataset(SOURCE).frame(0)
    _Scripted.script = [(502, {}), (504, {})]
    code, body = c.put_keyframe("m-000000000001", frame.keyframe_id, keyframe_parts(frame))  # idempotent PUT
    assert code == 200 and body["selected"]
    assert [m for m, _ in _Scripted.seen[-3:]] == ["PUT", "PUT", "PUT"]

    _Scripted.script = [(503, {})] * 10  # unavailable without a hint: the last answer after the policy's attempts
    n = len(_Scripted.seen)
    with pytest.raises(ApiError) as e:
        c.map_status("m-000000000001")
    assert e.value.status_code == 503 and len(_Scripted.seen) - n == FAST.attempts
    _Scripted.script = [(503, {"Retry-After": "0"})] * 10  # backpressure: waited out up to throttle_attempts
    n = len(_Scripted.seen)
    with pytest.raises(ApiError):
        c.map_status("m-000000000001")
    assert len(_Scripted.seen) - n == FAST.throttle_attempts
    c.close()


def test_429_and_503_wait_as_retry_after_says_for_any_method(scripted: str) -> None:
    waits: list[tuple[int, float]] = []
    c = ScarfClient(scripted, retry=FAST, on_throttle=lambda status, s: waits.append((status, s)))
    _Scripted.script = [(429, {"Retry-After": "0.2"}), (503, {"Retry-After": "0"}), (503, {})]
    assert c.create_map("x")["map_id"] == "m-000000000001"  # a throttled POST was not processed: sent again
    assert waits[:2] == [(429, 0.2), (503, 0.0)]
    assert 0 < waits[2][1] <= FAST.max_backoff  # no Retry-After: the back-off
    assert [m for m, _ in _Scripted.seen] == ["POST"] * 4
    c.close()


def test_connection_refused_is_retried_until_the_server_is_up() -> None:
    port = free_port()
    started: list[ThreadingHTTPServer] = []
    _Scripted.script, _Scripted.seen = [], []

    def start_on_second_retry(why: str, seconds: float) -> None:
        if len(reasons) == 1:
            httpd, _ = _serve(port)
            started.append(httpd)
        reasons.append(why)

    reasons: list[str] = []
    c = ScarfClient(f"http://127.0.0.1:{port}", retry=FAST, on_retry=start_on_second_retry)
    try:
        assert c.create_map("x")["map_id"] == "m-000000000001"  # a POST that never reached a server is safe
        assert reasons == ["ConnectError", "ConnectError"] and _Scripted.seen == [("POST", "/v1/maps")]
    finally:
        c.close()
        for httpd in started:
            httpd.shutdown()
            httpd.server_close()
    c = ScarfClient(f"http://127.0.0.1:{free_port()}", retry=FAST)
    with pytest.raises(httpx.ConnectError):  # nobody there at all: the error after the policy's attempts
        c.map_status("m-000000000001")
    c.close()


class _Dropping(BaseHTTPRequestHandler):
    """Serves ``BODY`` with an ETag; the first GET sends half of it and drops the connection, a later one with
    Range + If-Range sends the rest (206). Records the Range headers it got."""

    BODY = bytes(range(256)) * 400
    ranges: ClassVar[list[str | None]] = []
    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:
        self.ranges.append(self.headers.get("Range"))
        start = 0
        if self.headers.get("Range") and self.headers.get("If-Range") == '"v1"':
            start = int(self.headers["Range"].split("=")[1].rstrip("-"))
        self.send_response(206 if start else 200)
        self.send_header("ETag", '"v1"')
        self.send_header("Content-Length", str(len(self.BODY) - start))
        if start:
            self.send_header("Content-Range", f"bytes {start}-{len(self.BODY) - 1}/{len(self.BODY)}")
        self.end_headers()
        if len(self.ranges) == 1:
            self.wfile.write(self.BODY[: len(self.BODY) // 2])
            self.wfile.flush()
            self.close_connection = True
            self.connection.shutdown(2)
            return
        self.wfile.write(self.BODY[start:])

    def log_message(self, format: str, *args: Any) -> None:
        pass


def test_a_dropped_download_is_retried_and_continued_with_range(tmp_path: Path) -> None:
    _Dropping.ranges = []
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Dropping)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    retries: list[str] = []
    c = ScarfClient(f"http://127.0.0.1:{httpd.server_address[1]}", retry=FAST,
                    on_retry=lambda why, s: retries.append(why))
    try:
        n = c.download("/v1/maps/m-000000000001/map.ply", tmp_path / "map.ply")
    finally:
        c.close()
        httpd.shutdown()
        httpd.server_close()
    assert n == len(_Dropping.BODY) and (tmp_path / "map.ply").read_bytes() == _Dropping.BODY
    half = len(_Dropping.BODY) // 2
    assert _Dropping.ranges == [None, f"bytes={half}-"] and len(retries) == 1  # only the missing half again
    assert not list(tmp_path.glob("*.part*"))


def test_parse_sse_follows_the_event_stream_rules() -> None:
    text = ": comment\n\nid: 7\nevent: submap\ndata: {\"a\":\ndata:  1}\n\nevent: map\ndata: not json\n\n" \
           "id: 9\ndata: {\"b\": 2}\n\n"
    assert list(parse_sse(iter(text.split("\n")))) == [
        Event("submap", {"a": 1}, "7"), Event("map", {"text": "not json"}, None), Event("message", {"b": 2}, "9")]


def _sse_events(url: str, map_id: str, last_event_id: str | None, want: int) -> list[tuple[str | None, str, dict]]:
    """The first ``want`` events of a raw SSE connection (httpx), with Last-Event-ID when given."""
    headers = {"Last-Event-ID": last_event_id} if last_event_id else {}
    got: list[tuple[str | None, str, dict]] = []
    with httpx.stream("GET", f"{url}/v1/maps/{map_id}/events", headers=headers, timeout=30) as r:
        assert r.status_code == 200
        for ev in parse_sse(r.iter_lines()):
            got.append((ev.id, ev.event, ev.data))
            if len(got) == want:
                break
    return got


def test_reconnect_with_last_event_id_gets_only_newer_events(live_server: Any) -> None:
    c = ScarfClient(live_server.url)
    map_id = c.create_map("sse", {**SMALL_MAP, "batch_size": 8})["map_id"]
    ds = load_dataset(SOURCE)
    ids = [ds.frame(i).keyframe_id for i in range(4)]
    sub = c.subscribe(map_id)
    it = iter(sub)
    assert next(it).event == "map"  # the snapshot on connect
    for i in range(4):
        c.upload(map_id, ds.frame(i))
    first = [next(it) for _ in range(4)]
    assert [e.data["keyframe_id"] for e in first] == ids and all(e.id for e in first)
    sub.close()

    # a new connection that says it has seen the second keyframe event: the snapshot, then the 3rd and 4th only
    got = _sse_events(live_server.url, map_id, first[1].id, 3)
    assert got[0][1] == "map" and got[0][0] is None
    assert [(i, e, d["keyframe_id"]) for i, e, d in got[1:]] == [(first[2].id, "keyframe", ids[2]),
                                                                  (first[3].id, "keyframe", ids[3])]
    # without Last-Event-ID: the snapshot, then only what happens next
    c.upload(map_id, ds.frame(4))
    with httpx.stream("GET", f"{live_server.url}/v1/maps/{map_id}/events", timeout=30) as r:
        lines = r.iter_lines()
        evs = parse_sse(lines)
        assert next(evs).event == "map"
        c.upload(map_id, ds.frame(5))
        assert next(evs).data["keyframe_id"] == ds.frame(5).keyframe_id
    c.close()


def test_subscription_reconnects_after_a_dropped_stream_without_repeats(live_server: Any) -> None:
    c = ScarfClient(live_server.url, retry=FAST)
    map_id = c.create_map("sse", {**SMALL_MAP, "batch_size": 8})["map_id"]
    ds = load_dataset(SOURCE)
    sub = c.subscribe(map_id)
    it = iter(sub)
    assert next(it).event == "map"
    c.upload(map_id, ds.frame(0))
    assert next(it).data["keyframe_id"] == ds.frame(0).keyframe_id
    assert sub._response is not None
    sub._response.close()  # the connection drops (not closed by the user): the subscription reconnects
    c.upload(map_id, ds.frame(1))
    rest = [next(it) for _ in range(2)]
    assert [e.event for e in rest] == ["map", "keyframe"] and sub.reconnects == 1
    assert rest[1].data["keyframe_id"] == ds.frame(1).keyframe_id
    sub.close()
    c.close()


@pytest.mark.slow  # maps a short sequence
def test_typed_results_list_delete_and_submap_download(live_server: Any, tmp_path: Path) -> None:
    c = ScarfClient(live_server.url)
    ds = load_dataset(SOURCE)
    keep = c.create_map("keep", SMALL_MAP)["map_id"]
    gone = c.create_map("gone")["map_id"]
    for i in range(5):
        created, out = c.get_keyframe_put(keep, ds.frame(i).keyframe_id, keyframe_parts(ds.frame(i)))
        assert created and out.keyframe_id == ds.frame(i).keyframe_id
    assert c.get_flush(keep).submap_ids
    c.wait_idle(keep, timeout=300)
    st = c.get_map(keep)
    assert isinstance(st, MapStatus) and st.idle and st.keyframes.received == 5
    subs = c.get_submaps(keep)
    assert subs and all(isinstance(s, SubmapOut) and s.state == "done" for s in subs)
    tj = c.get_trajectory(keep)
    assert isinstance(tj, Trajectory) and [p.keyframe_id for p in tj.poses] == [
        ds.frame(i).keyframe_id for i in range(5)]
    n = c.download_submap(keep, subs[0].submap_id, tmp_path / "sm.ply")
    assert n == (tmp_path / "sm.ply").stat().st_size and (tmp_path / "sm.ply").read_bytes().startswith(b"ply")
    assert {m.map_id for m in c.get_maps(page_size=1)} == {keep, gone}
    c.delete_map(gone)
    assert [m["map_id"] for m in c.list_maps()] == [keep]
    with pytest.raises(ApiError) as e:
        c.delete_map(gone)
    assert e.value.status_code == 404
    c.close()


BLOCKER = """
import importlib.abc, sys
BLOCKED = {"torch", "torchvision", "cv2", "open3d", "gtsam", "kornia", "scipy", "matplotlib", "fastapi",
           "uvicorn", "redis", "dramatiq", "starlette", "depth_anything_3"}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked: {name}")
        return None
sys.meta_path.insert(0, Block())
import scarf_service.client as c
from scarf_service.client import ScarfClient, RetryPolicy
from scarf_service.schemas import MapStatus
heavy = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
assert not heavy, heavy
print("ok", sorted(m for m in sys.modules if m.startswith("scarf_service")))
"""


def test_client_imports_without_the_server_stack() -> None:
    """What a robot's uploader installs (``scarf-service[client]``): httpx, numpy, pydantic, Pillow."""
    res = subprocess.run([sys.executable, "-c", BLOCKER], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[2])
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.startswith("ok")
