"""`scarf replay` against real servers on loopback: ROS 1 and ROS 2 bags end to end, --concurrency (per-session
order kept), --trajectory-update at a frame with loop pairs, progress from the event stream, the summary."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from scarf_service.client import ScarfClient, keyframe_parts
from scarf_service.datasets.loader import load_dataset
from scarf_service.geometry.se3 import make_pose
from scarf_service.io.trajectory import format_tum, parse_tum
from scarf_service.replay import Uploader, trajectory_update_body
from tests.service.cli_support import CONFIG, SOURCE
from tests.service.cli_support import run_cli as _run


def _replay_bag(srv: Any, bag: str, out: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    from tests.datasets.rosbag_support import frames

    code, stdout, err = _run(capsys, "replay", bag, "--url", srv.url, "--out", str(out), "--config", CONFIG)
    assert code == 0, err
    report = json.loads((out / "report.json").read_text())
    n = len(frames())
    assert report["uploaded"] == {"new": n, "already_there": 0, "frames": n}
    assert report["keyframes"] == {"received": n, "selected": n}
    assert report["submaps"]["failed"] == 0 and report["submaps"]["done"] >= 3 and report["map_points"] > 1000
    assert f"map id:     {report['map_id']}" in stdout and str((out / "map.ply").resolve()) in stdout
    # the map's trajectory is the SLAM poses of the bag, at the image stamps
    stamps, T = parse_tum((out / "trajectory.txt").read_text())
    ref = frames()
    from tests.datasets.rosbag_support import T0

    assert np.allclose(stamps, [T0 + f.timestamp for f in ref], atol=1e-6)
    assert np.allclose(T, np.stack([f.T_world_cam for f in ref]), atol=1e-5)
    return report


@pytest.mark.slow  # maps 12 frames
def test_replay_of_a_ros2_mcap_bag(live_server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("rosbags")
    from tests.datasets.rosbag_support import frames, write_ros2_bag

    bag = write_ros2_bag(tmp_path / "run", frames(), "mcap")
    _replay_bag(live_server, str(bag), tmp_path / "out", capsys)


@pytest.mark.slow  # maps 12 frames
def test_replay_of_a_ros1_bag(live_server: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("rosbags")
    from tests.datasets.rosbag_support import frames, write_ros1_bag

    bag = write_ros1_bag(tmp_path / "run.bag", frames())
    _replay_bag(live_server, f"{bag}?axes=ros", tmp_path / "out", capsys)


class _Recording(ScarfClient):
    """Records the keyframe PUTs in flight (real ones, to a real server): the most at once, and per session the
    order in which they were sent and answered."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.lock = threading.Lock()
        self.in_flight: dict[str, int] = {}
        self.most = 0
        self.sent: list[str] = []
        self.session_of: dict[str, str] = {}
        self.overlap_in_session = False
        self.rendezvous = threading.Barrier(2, timeout=20)  # the first two PUTs wait for each other
        self.calls = 0

    def put_keyframe(self, map_id: str, keyframe_id: str, parts: dict[str, tuple[str, bytes, str]],
                     max_attempts: int | None = None) -> tuple[int, dict[str, Any]]:
        session = self.session_of[keyframe_id]
        with self.lock:
            self.overlap_in_session |= self.in_flight.get(session, 0) > 0
            self.in_flight[session] = self.in_flight.get(session, 0) + 1
            self.most = max(self.most, sum(self.in_flight.values()))
            self.sent.append(keyframe_id)
            self.calls += 1
            meet = self.calls <= 2
        try:
            if meet:  # only possible when two uploads are in flight at once (BrokenBarrierError otherwise)
                self.rendezvous.wait()
            return super().put_keyframe(map_id, keyframe_id, parts, max_attempts)
        finally:
            with self.lock:
                self.in_flight[session] -= 1


def test_concurrent_uploads_keep_each_sessions_order(live_server: Any) -> None:
    """Two robots' sessions interleaved, 4 in flight: the sessions overlap, but a session's new keyframes go one
    after the other in order, so the server selects and batches each as a sequential run would."""
    config = {"processing_resolution": 126, "keyframe_selection": "all", "batch_size": 4}
    sessions = {s: load_dataset(f"{SOURCE}&session={s}&frames=6") for s in ("a", "b")}
    client = _Recording(live_server.url)
    map_id = client.create_map("two robots", config)["map_id"]
    order = {s: [f"{s}-{i}" for i in range(6)] for s in sessions}
    up = Uploader(client, map_id, concurrency=4)
    for i in range(6):
        for s, ds in sessions.items():
            f = ds.frame(i)
            client.session_of[f"{s}-{i}"] = s
            up.submit(f"{s}-{i}", s, keyframe_parts(f))
    up.drain()
    up.close()
    assert (up.new, up.again) == (12, 0)
    assert client.most == 2 and not client.overlap_in_session  # one per session at a time, both at once
    for s in sessions:
        assert [k for k in client.sent if k.startswith(f"{s}-")] == order[s]
    subs = [x for x in client.submaps(map_id)]
    by_session = {s: [x["keyframe_ids"] for x in subs if x["session"] == s] for s in sessions}
    assert by_session == {s: [order[s][0:4]] for s in sessions}  # batches of 4 in upload order
    # a resume: keyframes already there are sent in parallel (they change nothing on the server)
    client.sent.clear()
    client.most = client.calls = 0
    client.rendezvous.reset()
    up = Uploader(client, map_id, concurrency=4, existing=set(client.session_of))
    for i in range(6):
        f = sessions["a"].frame(i)
        up.submit(f"a-{i}", "a", keyframe_parts(f))
    up.drain()
    up.close()
    assert (up.new, up.again) == (0, 6) and client.most > 1
    client.close()


def test_trajectory_update_body_keeps_only_uploaded_keyframes(tmp_path: Path) -> None:
    ds = load_dataset(SOURCE)
    stamps = np.array([ds.frame(i).timestamp for i in range(10)])
    T = np.stack([ds.frame(i).T_world_cam for i in range(10)])
    (tmp_path / "c.tum").write_text(format_tum(stamps, T))
    uploaded = {ds.frame(i).keyframe_id: ds.frame(i).timestamp for i in range(6)}
    body, left_out = trajectory_update_body(tmp_path / "c.tum", uploaded, [("room-00000", "room-00005")])
    assert left_out == 4 and [p["keyframe_id"] for p in body["poses"]] == list(uploaded)
    assert body["loop_closures"] == [{"a": "room-00000", "b": "room-00005"}]
    later = {"keyframe_id": "room-00009", "position": [0, 0, 0], "orientation_xyzw": [0, 0, 0, 1]}
    (tmp_path / "c.json").write_text(json.dumps({"poses": [*body["poses"][:2], later],
                                                 "loop_closures": [{"a": "room-00001", "b": "room-00004"}]}))
    body, left_out = trajectory_update_body(tmp_path / "c.json", uploaded, [("room-00000", "room-00005")])
    assert left_out == 1 and len(body["poses"]) == 2 and len(body["loop_closures"]) == 2


@pytest.mark.slow  # maps 10 frames
def test_replay_with_concurrency_and_a_loop_closure_update(live_server: Any, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    ds = load_dataset(SOURCE)
    stamps = np.array([ds.frame(i).timestamp for i in range(10)])
    shift = make_pose(np.eye(3), np.array([0.0, 0.02, 0.0]))
    corrected = np.stack([shift @ ds.frame(i).T_world_cam for i in range(10)])
    (tmp_path / "corrected.tum").write_text(format_tum(stamps, corrected))
    code, out, err = _run(capsys, "replay", SOURCE, "--url", live_server.url, "--out", str(tmp_path / "o"),
                          "--config", CONFIG, "--concurrency", "3", "--trajectory-update",
                          str(tmp_path / "corrected.tum"), "--at", "6", "--loop", "room-00000,room-00005")
    assert code == 0, err
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["uploaded"] == {"new": 10, "already_there": 0, "frames": 10} and report["concurrency"] == 3
    assert report["trajectory_updates"] == [{"after_frames": 6, "poses": 6, "loop_closures": 1, "left_out": 4,
                                             "trajectory_version": 1}]
    assert "trajectory update after 6 frames: 6 poses, 1 loop closures" in err
    assert "trajectory: update after 6 frames (6 poses, 1 loop closures) -> version 1" in out
    assert report["submaps"]["failed"] == 0 and report["map_points"] > 1000
    # the first 6 keyframes carry the corrected poses, the last 4 the uploaded ones
    _, T = parse_tum((tmp_path / "o" / "trajectory.txt").read_text())
    assert np.allclose(T[:6], corrected[:6], atol=1e-6)
    assert np.allclose(T[6:], np.stack([ds.frame(i).T_world_cam for i in range(6, 10)]), atol=1e-6)
    # progress came from the event stream: keyframe and submap events were seen, mapping and download reported
    assert report["events"].get("keyframe") == 10 and report["events"].get("submap", 0) >= 2
    assert report["events"].get("trajectory") == 1
    assert "mapping" in err and "download" in err and "map.ply: assembling and downloading" in err
    progress = [line for line in err.splitlines() if line.startswith(("upload ", "mapping ", "download MB "))]
    assert len(progress) == len(set(progress))  # each progress line once (downloads report per chunk)
    # the report's quality is `scarf eval` on the same outputs, number for number
    o = tmp_path / "o"
    code, _, err = _run(capsys, "eval", "--gt", SOURCE, "--map", str(o / "map.ply"), "--trajectory",
                        str(o / "trajectory.txt"), "--json", str(tmp_path / "eval.json"))
    assert code == 0, err
    scored = json.loads((tmp_path / "eval.json").read_text())
    assert report["quality"] == {k: v for k, v in scored["map"].items() if isinstance(v, float | int)}
    assert report["quality_warnings"] == scored["warnings"] == []


def test_replay_option_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "replay", SOURCE, "--out", str(tmp_path), "--loop", "a,b")
    assert code == 2 and "--loop needs --trajectory-update" in err
    code, _, err = _run(capsys, "replay", SOURCE, "--out", str(tmp_path), "--trajectory-update", "x.tum",
                        "--loop", "ab")
    assert code == 2 and "two keyframe ids as A,B" in err
    code, _, err = _run(capsys, "replay", SOURCE, "--out", str(tmp_path), "--trajectory-update",
                        str(tmp_path / "nope.tum"), "--at", "3")
    assert code == 2 and "no such file" in err  # before anything is uploaded
    code, _, err = _run(capsys, "replay", SOURCE, "--out", str(tmp_path), "--at", "3")
    assert code == 2 and "--at needs --trajectory-update" in err
    code, _, err = _run(capsys, "replay", SOURCE, "--out", str(tmp_path), "--concurrency", "0")
    assert code == 2 and "--concurrency must be at least 1" in err
