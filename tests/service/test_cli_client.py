"""`scarf replay --resume/--map-id/--rate`, `scarf status`, `scarf download`, `scarf trajectory` and their friendly
errors, against real servers on loopback."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from scarf_service.cli import main
from scarf_service.client import ScarfClient, keyframe_parts
from scarf_service.datasets.loader import load_dataset
from scarf_service.io.trajectory import parse_tum
from tests.conftest import free_port
from tests.service.cli_support import CONFIG, SOURCE
from tests.service.cli_support import run_cli as _run


@pytest.mark.slow  # two mapping runs over HTTP
def test_limited_replay_resumed_gives_one_map_with_every_keyframe_once(
        live_server_factory: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    srv = live_server_factory()
    client = ScarfClient(srv.url)
    for i in range(3):  # other maps, so that the map list has several pages below
        client.create_map(f"other {i}")
    code, out, err = _run(capsys, "replay", SOURCE, "--url", srv.url, "--out", str(tmp_path / "a"), "--name", "lab",
                          "--config", CONFIG, "--limit", "4")
    assert code == 0, err
    first = json.loads((tmp_path / "a" / "report.json").read_text())
    assert first["uploaded"] == {"new": 4, "already_there": 0, "frames": 4}
    assert f"map id:     {first['map_id']}" in out and "4 uploaded, 0 already there" in out
    assert str((tmp_path / "a" / "map.ply").resolve()) in out

    # the rerun finds the map by its name, following the pages of GET /v1/maps (2 maps a page here)
    pages = list(client.list_maps(page_size=2))
    assert len(pages) == 4 and len({m["map_id"] for m in pages}) == 4
    code, out, err = _run(capsys, "replay", SOURCE, "--url", srv.url, "--out", str(tmp_path / "b"), "--name", "lab",
                          "--resume", "--rate", "10", "--config", CONFIG)
    assert code == 0, err
    assert "resuming map 'lab'" in err and "Traceback" not in err
    assert "--config applies to new maps only" in err
    second = json.loads((tmp_path / "b" / "report.json").read_text())
    assert second["map_id"] == first["map_id"]
    assert second["uploaded"] == {"new": 6, "already_there": 4, "frames": 10}
    assert second["upload_seconds"] >= 0.9 - 0.05  # 10 uploads paced at 10 Hz
    assert [m["map_id"] for m in client.list_maps() if m["name"] == "lab"] == [first["map_id"]]
    st = client.map_status(first["map_id"])
    assert st["keyframes"] == {"received": 10, "selected": 10} and st["submaps"]["failed"] == 0
    stamps, _ = parse_tum((tmp_path / "b" / "trajectory.txt").read_text())
    assert len(stamps) == 10 and len(set(stamps.tolist())) == 10

    # --map-id: the same map again, nothing new
    code, out, err = _run(capsys, "replay", SOURCE, "--url", srv.url, "--out", str(tmp_path / "c"),
                          "--map-id", first["map_id"])
    assert code == 0, err
    assert "0 uploaded, 10 already there; the map has 10 received" in out
    client.close()


class _ThrottlingHandler(BaseHTTPRequestHandler):
    """Answers the first PUT with 503 + Retry-After: 1, every later one with 201."""

    puts: ClassVar[list[float]] = []

    def do_PUT(self) -> None:
        self.rfile.read(int(self.headers.get("Content-Length", "0")))
        self.puts.append(time.monotonic())
        first = len(self.puts) == 1
        body = json.dumps({"detail": "queue full"} if first else {"keyframe_id": "kf-0", "selected": True}).encode()
        self.send_response(503 if first else 201)
        if first:
            self.send_header("Retry-After", "1")
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass


@pytest.fixture
def throttling_server() -> Iterator[str]:
    _ThrottlingHandler.puts = []
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _ThrottlingHandler)
    th = threading.Thread(target=httpd.serve_forever, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()
    th.join(5)


def test_upload_waits_out_a_503_as_retry_after_says(throttling_server: str) -> None:
    seen: list[tuple[int, float]] = []
    client = ScarfClient(throttling_server, on_throttle=lambda status, s: seen.append((status, s)))
    frame = load_dataset(SOURCE).frame(0)
    code, body = client.put_keyframe("m-000000000000", frame.keyframe_id, keyframe_parts(frame))
    client.close()
    assert code == 201 and body["selected"]
    assert seen == [(503, 1.0)]
    puts = _ThrottlingHandler.puts
    assert len(puts) == 2 and puts[1] - puts[0] >= 0.95


def test_server_down_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    code, _, err = _run(capsys, "replay", SOURCE, "--url", url, "--out", str(tmp_path), "--limit", "2")
    assert code == 1
    *retries, last = err.splitlines()  # the client retries a refused connection (with back-off), then gives up
    assert retries and all(x.startswith("no answer (ConnectError), retrying in ") for x in retries)
    assert last.startswith(f"scarf: cannot reach the scarf server at {url}") and "Traceback" not in err
    for cmd in (["status", "m-000000000000"], ["download", "m-000000000000", "--out", str(tmp_path / "m.ply")],
                ["trajectory", "m-000000000000"]):
        code, _, err = _run(capsys, *cmd, "--url", url)
        assert code == 1 and "cannot reach the scarf server" in err and "Traceback" not in err


def test_server_down_from_the_installed_command(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "scarf"
    res = subprocess.run([str(exe), "status", "m-000000000000", "--url", f"http://127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert "cannot reach the scarf server" in res.stderr and "Traceback" not in res.stderr


def test_bad_config_json_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "replay", SOURCE, "--out", str(tmp_path), "--config", "{batch_size: 6}")
    assert code == 2
    assert err.startswith("scarf: configuration error: --config is not valid JSON") and "Traceback" not in err
    code, _, err = _run(capsys, "replay", SOURCE, "--out", str(tmp_path), "--config", "[6]")
    assert code == 2 and "--config must be a JSON object" in err


def test_problem_json_detail_is_printed(live_server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "replay", SOURCE, "--url", live_server.url, "--out", str(tmp_path),
                        "--config", '{"no_such_key": 1}')
    assert code == 1 and err.startswith("scarf: the server answered 422: ") and "no_such_key" in err
    assert "Traceback" not in err and err.count("\n") == 1
    code, _, err = _run(capsys, "status", "m-000000000000", "--url", live_server.url)
    assert code == 1 and err.startswith("scarf: the server answered 404: ")
    code, _, err = _run(capsys, "replay", SOURCE, "--url", live_server.url, "--out", str(tmp_path),
                        "--map-id", "m-000000000000")
    assert code == 1 and "404" in err


def test_api_key_from_the_environment(live_server_factory: Any, capsys: pytest.CaptureFixture[str],
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    srv = live_server_factory(api_keys="lab:s3cret")
    m = ScarfClient(srv.url, "s3cret").create_map("keyed")
    monkeypatch.delenv("SCARF_API_KEY", raising=False)
    code, _, err = _run(capsys, "status", m["map_id"], "--url", srv.url)
    assert code == 1 and "401" in err
    monkeypatch.setenv("SCARF_API_KEY", "s3cret")
    code, out, err = _run(capsys, "status", m["map_id"], "--url", srv.url)
    assert code == 0 and f"map {m['map_id']} (keyed)" in out
    code, out, _ = _run(capsys, "status", m["map_id"], "--url", srv.url, "--api-key", "wrong")
    assert code == 1


@pytest.mark.slow  # maps a short sequence
def test_status_download_and_trajectory_commands(live_server: Any, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    client = ScarfClient(live_server.url)
    ds = load_dataset(SOURCE)
    map_id = client.create_map("cmds", json.loads(CONFIG))["map_id"]
    for i in range(4):
        client.upload(map_id, ds.frame(i))
    client.flush(map_id)
    client.wait_idle(map_id, timeout=300)

    code, out, err = _run(capsys, "status", map_id, "--url", live_server.url)
    assert code == 0, err
    assert f"map {map_id} (cmds): idle" in out and "keyframes: 4 received, 4 selected" in out
    code, out, _ = _run(capsys, "status", map_id, "--url", live_server.url, "--json")
    assert code == 0 and json.loads(out)["keyframes"]["received"] == 4

    full = client.http.get(f"/v1/maps/{map_id}/map.ply", params={"voxel_size": 0.02})
    etag, body = full.headers["ETag"], full.content
    assert len(body) > 1000
    out_ply = tmp_path / "dl" / "map.ply"
    code, out, err = _run(capsys, "download", map_id, "--url", live_server.url, "--out", str(out_ply))
    assert code == 0, err
    assert out_ply.read_bytes() == body and f"{len(body)} bytes" in out
    assert not list(out_ply.parent.glob("*.part*"))

    # a partial download is continued with Range: only the missing tail is fetched (the prefix on disk is
    # kept as it is, marked here so that a re-download would show)
    part = tmp_path / "resumed.ply.part"
    part.write_bytes(b"X" * 500)
    (tmp_path / "resumed.ply.part.etag").write_text(etag)
    code, _, err = _run(capsys, "download", map_id, "--url", live_server.url, "--out", str(tmp_path / "resumed.ply"))
    assert code == 0, err
    assert (tmp_path / "resumed.ply").read_bytes() == b"X" * 500 + body[500:]
    assert not part.exists()
    # a .part of another version (stale ETag) is started over
    part.write_bytes(b"X" * 500)
    (tmp_path / "resumed.ply.part.etag").write_text('"stale"')
    code, _, err = _run(capsys, "download", map_id, "--url", live_server.url, "--out", str(tmp_path / "resumed.ply"))
    assert code == 0, err
    assert (tmp_path / "resumed.ply").read_bytes() == body
    code, _, err = _run(capsys, "download", map_id, "--url", live_server.url, "--submap", "sm-000000",
                        "--out", str(tmp_path / "sm0.ply"))
    assert code == 0, err
    sm0 = client.http.get(f"/v1/maps/{map_id}/submaps/sm-000000/points.ply")
    assert sm0.status_code == 200 and (tmp_path / "sm0.ply").read_bytes() == sm0.content

    # trajectory: print (TUM), send TUM text, send JSON (by extension)
    code, tum, _ = _run(capsys, "trajectory", map_id, "--url", live_server.url)
    assert code == 0
    stamps, T = parse_tum(tum)
    assert len(stamps) == 4
    (tmp_path / "poses.tum").write_text(tum)
    code, out, err = _run(capsys, "trajectory", map_id, "--url", live_server.url, "--put", str(tmp_path / "poses.tum"))
    assert code == 0, err
    assert out.strip() == f"map {map_id}: trajectory version 1"
    kf_ids = [f"{r['keyframe_id']}" for r in client.http.get(f"/v1/maps/{map_id}/trajectory").json()["poses"]]
    moved = [{"keyframe_id": kf, "position": (T[i, :3, 3] + [0.1, 0.0, 0.0]).tolist(),
              "orientation_xyzw": [0.0, 0.0, 0.0, 1.0]} for i, kf in enumerate(kf_ids)]
    (tmp_path / "poses.json").write_text(json.dumps({"poses": moved, "loop_closures": []}))
    code, out, err = _run(capsys, "trajectory", map_id, "--url", live_server.url, "--put", str(tmp_path / "poses.json"))
    assert code == 0, err
    assert out.strip() == f"map {map_id}: trajectory version 2"
    _, T2 = parse_tum(client.trajectory_tum(map_id))
    assert np.allclose(T2[:, :3, 3], T[:, :3, 3] + [0.1, 0.0, 0.0], atol=1e-6)
    code, _, err = _run(capsys, "trajectory", map_id, "--url", live_server.url, "--put", str(tmp_path / "nope.tum"))
    assert code == 2 and "no such file" in err
    client.close()


@pytest.mark.slow  # maps a short sequence
def test_replay_of_a_posed_folder(live_server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tests.datasets.test_posed_folder import write_posed_folder

    write_posed_folder(tmp_path / "seq", n=6)
    code, _, err = _run(capsys, "replay", str(tmp_path / "seq"), "--url", live_server.url, "--out",
                          str(tmp_path / "out"), "--config", CONFIG)
    assert code == 0, err
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["uploaded"] == {"new": 6, "already_there": 0, "frames": 6}
    assert report["keyframes"] == {"received": 6, "selected": 6} and report["map_points"] > 500
    client = ScarfClient(live_server.url)
    kfs = [p["keyframe_id"] for p in client.http.get(f"/v1/maps/{report['map_id']}/trajectory").json()["poses"]]
    client.close()
    assert kfs == [f"kf-{i:06d}" for i in range(6)]  # the ids of the README's curl walkthrough


def _wait_refused(url: str, timeout: float = 20.0) -> None:
    import httpx

    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            httpx.get(f"{url}/healthz", timeout=1)
        except httpx.TransportError:
            return
        time.sleep(0.1)
    raise AssertionError(f"{url} still answers")


@pytest.mark.slow  # a subprocess replay, killed, then resumed against a restarted server
def test_throttled_replay_killed_then_resumed(live_server_factory: Any, tmp_path: Path) -> None:
    import queue as queue_mod

    data_dir = tmp_path / "data"
    # no workers and a queue of 1: the second submap's upload is answered 503 + Retry-After, and stays so
    stuck = live_server_factory(data_dir=data_dir, embedded_workers=0, max_queue_depth=1)
    exe = Path(sys.executable).parent / "scarf"
    proc = subprocess.Popen([str(exe), "replay", SOURCE, "--url", stuck.url, "--out", str(tmp_path / "a"),
                             "--name", "robot 7", "--config", CONFIG], stderr=subprocess.PIPE, text=True)
    lines: queue_mod.Queue[str] = queue_mod.Queue()
    assert proc.stderr is not None
    reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True)  # type: ignore[union-attr]
    reader.start()
    seen: list[str] = []
    try:
        t_end = time.monotonic() + 90
        while not any("throttled (503), retrying in 5 s" in x for x in seen):
            assert time.monotonic() < t_end and proc.poll() is None, "".join(seen)
            with contextlib.suppress(queue_mod.Empty):
                seen.append(lines.get(timeout=1))
    finally:
        proc.kill()
        proc.wait(30)
        reader.join(10)
    assert not any("Traceback" in x for x in seen)
    stuck.server.should_exit = True  # type: ignore[attr-defined]
    _wait_refused(stuck.url)

    srv = live_server_factory(data_dir=data_dir)
    client = ScarfClient(srv.url)
    before = [m for m in client.list_maps() if m["name"] == "robot 7"]
    assert len(before) == 1 and 0 < before[0]["keyframes"]["received"] < 10
    done = before[0]["keyframes"]["received"]
    code = main(["replay", SOURCE, "--url", srv.url, "--out", str(tmp_path / "b"), "--name", "robot 7", "--resume",
                 "--config", CONFIG])
    assert code == 0
    report = json.loads((tmp_path / "b" / "report.json").read_text())
    assert report["map_id"] == before[0]["map_id"]
    assert report["uploaded"] == {"new": 10 - done, "already_there": done, "frames": 10}
    assert [m["map_id"] for m in client.list_maps() if m["name"] == "robot 7"] == [before[0]["map_id"]]
    st = client.map_status(report["map_id"])
    assert st["keyframes"] == {"received": 10, "selected": 10} and st["submaps"]["failed"] == 0
    client.close()
