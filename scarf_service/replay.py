"""`scarf replay` (a dataset through a running server's HTTP API) and `scarf demo` (the same against an
embedded server started in-process)."""

from __future__ import annotations

import json
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Sequence, Sized
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.client import Event, ScarfClient, keyframe_parts
from scarf_service.datasets.loader import load_dataset
from scarf_service.errors import ConfigError

_last_progress: dict[str, tuple[int, int]] = {}  # label -> the (done, total) shown last


def _progress(done: int, total: int, label: str) -> None:
    """A progress bar on a terminal; a line per quarter otherwise (logs, CI). A call that repeats the last
    (done, total) of its label shows nothing (downloads report per chunk, status polls repeat)."""
    total = max(total, 1)
    if _last_progress.get(label) == (done, total):
        return
    _last_progress[label] = (done, total)
    if sys.stderr.isatty():
        width = 30
        filled = int(width * done / total)
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total}")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()
    elif done == total or (4 * done) // total != (4 * (done - 1)) // total:
        sys.stderr.write(f"{label} {done}/{total}\n")


def write_report(out: Path, status: dict[str, Any], submaps: list[dict[str, Any]],
                 extra: dict[str, Any]) -> dict[str, Any]:
    """report.json and a short report.md: counts, per-stage timings, scales."""
    stages: dict[str, list[float]] = {}
    for s in submaps:
        for k, v in (s.get("timings") or {}).items():
            stages.setdefault(k, []).append(v)
    report = {
        "map_id": status["map_id"], "keyframes": status["keyframes"], "submaps": status["submaps"],
        "map_version": status["map_version"], "last_error": status["last_error"],
        "stage_seconds_mean": {k: sum(v) / len(v) for k, v in stages.items()},
        "submap_scales": {s["submap_id"]: s["scale"] for s in submaps},
        "points_per_submap": {s["submap_id"]: s["point_count"] for s in submaps},
        **extra,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    lines = [f"# scarf run: map {status['map_id']}", "",
             f"- keyframes received {status['keyframes']['received']}, selected {status['keyframes']['selected']}",
             f"- submaps done {status['submaps']['done']}, failed {status['submaps']['failed']}",
             f"- fused map: {extra.get('map_points', '?')} points, {extra.get('map_bytes', 0) / 1e6:.1f} MB",
             f"- wall time: {extra.get('seconds', 0):.1f} s", "",
             "![map preview](map.png)", "", "| stage | mean s per submap |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in report["stage_seconds_mean"].items()]
    if "quality" in extra:
        q = extra["quality"]
        lines += ["", f"Quality ({extra['quality_note']}): precision {q.get('precision', 0):.3f}, "
                      f"recall {q.get('recall', 0):.3f}, error {100 * q.get('error', 0):.2f} cm"]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return report


def quality_vs_ground_truth(ds: Sized, source: str, out: Path, n_frames: int) -> dict[str, Any]:
    """The report's quality: ``scarf eval --gt SOURCE --map map.ply --trajectory trajectory.txt`` itself
    (``eval.cli.evaluate``: the same alignment, filter, voxel and threshold, so the two agree), when the dataset
    has a true surface (synthetic worlds); {} otherwise."""
    if getattr(ds, "gt_surface", lambda: None)() is None:
        return {}
    from scarf_service.eval.cli import evaluate

    res = evaluate(source, map_ply=str(out / "map.ply"), trajectory=str(out / "trajectory.txt"))
    return {"quality": {k: v for k, v in res["map"].items() if isinstance(v, float | int)},
            "quality_note": f"as `scarf eval --gt '{source}' --map map.ply --trajectory trajectory.txt`: the fused "
                            f"map vs the true surface of the {len(ds)} frames ({n_frames} uploaded), threshold "
                            f"{100 * res['map']['threshold']:g} cm",
            "quality_warnings": res["warnings"]}


class Pacer:
    """Paces a loop at ``rate`` iterations per second (None or 0: as fast as possible); the schedule is absolute,
    so a slow upload is caught up on, not added to every later interval."""

    def __init__(self, rate: float | None) -> None:
        self.interval = 1.0 / rate if rate else 0.0
        self.t_next = time.monotonic()

    def wait(self) -> None:
        if not self.interval:
            return
        delay = self.t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self.t_next = max(self.t_next + self.interval, time.monotonic())


def _target_map(client: ScarfClient, name: str, config: dict[str, Any], map_id: str | None,
                resume: bool) -> tuple[str, str]:
    """(map id, how it was found): ``--map-id`` (must exist), ``--resume`` (the newest map called ``name``,
    created when there is none), else a new map."""
    if map_id:
        return client.map_status(map_id)["map_id"], "continuing the given map"
    if resume:
        found = client.find_map(name)
        if found is not None:
            return str(found["map_id"]), f"resuming map {name!r}"
    return str(client.create_map(name, config)["map_id"]), "new map"


class Uploader:
    """Keyframe PUTs with up to ``concurrency`` in flight. The server selects and batches each session's keyframes
    in the order they arrive (``jobs/ingest.py``), so a new keyframe is sent only once the previous one of its
    session was answered; keyframes the map already has (a resume) change nothing there and go in parallel, as do
    the uploads of different sessions. Counts: ``new`` (201), ``again`` (200, already there)."""

    def __init__(self, client: ScarfClient, map_id: str, concurrency: int = 1,
                 existing: Iterable[str] = (), on_done: Callable[[int], None] | None = None) -> None:
        if concurrency < 1:
            raise ConfigError(f"--concurrency must be at least 1, got {concurrency}")
        self.client, self.map_id = client, map_id
        self.pool = ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="scarf-upload")
        self.slots = threading.BoundedSemaphore(concurrency)  # bounds the prepared uploads held in memory
        self.existing = set(existing)
        self.last: dict[str, Future[int]] = {}  # the latest new upload of each session
        self.futures: list[Future[int]] = []
        self.new = self.again = 0
        self._lock = threading.Lock()
        self.on_done = on_done

    def submit(self, keyframe_id: str, session: str, parts: dict[str, tuple[str, bytes, str]]) -> Future[int]:
        """Queue one upload (blocks while ``concurrency`` uploads are queued or in flight)."""
        self.slots.acquire()
        before = None if keyframe_id in self.existing else self.last.get(session)

        def run() -> int:
            try:
                if before is not None:
                    before.result()  # the session's previous keyframe first (raises if it failed)
                code, _ = self.client.put_keyframe(self.map_id, keyframe_id, parts)
            finally:
                self.slots.release()
            with self._lock:  # the counts and the progress line in order
                if code == 201:
                    self.new += 1
                else:
                    self.again += 1
                if self.on_done:
                    self.on_done(self.new + self.again)
            return code

        fut = self.pool.submit(run)
        if keyframe_id not in self.existing:
            self.last[session] = fut
        self.futures.append(fut)
        return fut

    def drain(self) -> None:
        """Wait for every queued upload; the first failure is raised."""
        for fut in self.futures:
            fut.result()
        self.futures = [f for f in self.futures if not f.done()]

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def trajectory_update_body(path: Path, frames: dict[str, float], loops: Sequence[tuple[str, str]] = ()
                           ) -> tuple[dict[str, Any], int]:
    """A ``TrajectoryUpdate`` JSON body from a corrected trajectory file, restricted to the keyframes uploaded
    so far (``frames``: keyframe id -> timestamp): a TUM file's lines are matched by timestamp (within 1 ms, as
    the server does), a ``.json`` file's poses by id; ``loops`` (keyframe id pairs) are added to the file's own
    loop closures. Returns (body, lines left out because their keyframe is not uploaded yet)."""
    from scarf_service.geometry.se3 import pose_to_quat_t
    from scarf_service.io.trajectory import read_tum

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--trajectory-update {path}: no such file")
    pairs = [{"a": a, "b": b} for a, b in loops]
    if path.suffix.lower() == ".json":
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"--trajectory-update {path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        poses = [p for p in raw.get("poses", []) if p.get("keyframe_id") in frames]
        body = {"poses": poses, "loop_closures": list(raw.get("loop_closures", [])) + pairs}
        return body, len(raw.get("poses", [])) - len(poses)
    stamps, T = read_tum(path)
    ids = list(frames)
    kts = np.array([frames[k] for k in ids], np.float64)
    q, t = pose_to_quat_t(T)
    poses, left_out = [], 0
    for i, ts in enumerate(stamps):
        j = int(np.argmin(np.abs(kts - ts))) if len(kts) else -1
        if j < 0 or abs(kts[j] - ts) > 1e-3:
            left_out += 1
            continue
        poses.append({"keyframe_id": ids[j], "position": t[i].tolist(), "orientation_xyzw": q[i].tolist()})
    return {"poses": poses, "loop_closures": pairs}, left_out


class EventProgress:
    """Follows the map's event stream in a thread (``ScarfClient.subscribe``, reconnecting): counts the events by
    name and hands each to ``on_event``; ``changed`` is set on every event. The constructor returns once the
    stream is open (or after ``connect_timeout`` s: progress falls back to reading the status)."""

    def __init__(self, client: ScarfClient, map_id: str, on_event: Callable[[Event], None],
                 connect_timeout: float = 10.0) -> None:
        self.sub = client.subscribe(map_id)
        self.on_event = on_event
        self.counts: dict[str, int] = {}
        self.changed = threading.Event()
        self.error: str | None = None
        self.connected = threading.Event()
        self.thread = threading.Thread(target=self._run, name="scarf-events", daemon=True)
        self.thread.start()
        self.connected.wait(connect_timeout)  # the snapshot came: the server now relays every event of the map

    def _run(self) -> None:
        try:
            for ev in self.sub:
                self.connected.set()
                self.counts[ev.event] = self.counts.get(ev.event, 0) + 1
                self.on_event(ev)
                self.changed.set()
        except Exception as e:  # progress only: the replay goes on without it
            if not self.sub.closed:
                self.error = f"{type(e).__name__}: {e}"
        finally:
            self.connected.set()

    def close(self) -> None:
        self.sub.close()
        self.thread.join(5)


def replay(source: str, *, url: str, api_key: str | None, out: str | Path, name: str | None = None,
           config: dict[str, Any] | None = None, with_depth: bool = True, limit: int | None = None,
           quiet: bool = False, map_id: str | None = None, resume: bool = False,
           rate: float | None = None, concurrency: int = 1, trajectory_update: str | Path | None = None,
           update_at: int | None = None, loops: Sequence[tuple[str, str]] = ()) -> dict[str, Any]:
    """Upload every frame of ``source``, flush, wait until idle, download map.ply + trajectory.txt.

    ``map_id`` / ``resume`` continue an earlier (killed or limited) run in the same map: keyframes already there
    are answered 200 by the server and counted as ``already_there``. ``rate`` paces the uploads (Hz);
    ``concurrency`` uploads are in flight at most (see ``Uploader``). ``trajectory_update`` (TUM or JSON, see
    ``trajectory_update_body``) is sent with the loop-closure pairs ``loops`` once ``update_at`` frames (default:
    all) are uploaded. Progress comes from the map's event stream through mapping, assembly and download."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(source)
    n = min(len(ds), limit) if limit else len(ds)
    if update_at is not None and not 0 <= update_at <= n:
        raise ConfigError(f"--at must be between 0 and the {n} frames uploaded, got {update_at}")
    if update_at is not None and trajectory_update is None:
        raise ConfigError("--at needs --trajectory-update FILE")
    if trajectory_update is not None and not Path(trajectory_update).is_file():
        raise ConfigError(f"--trajectory-update {trajectory_update}: no such file")
    t0 = time.perf_counter()
    throttles = 0

    def say(msg: str) -> None:
        """A line of its own (after a progress bar's line on a terminal)."""
        if not quiet:
            if msg.startswith("\n") and not sys.stderr.isatty():
                msg = msg[1:]
            sys.stderr.write(msg + "\n")
            sys.stderr.flush()

    def throttled(status: int, seconds: float) -> None:
        nonlocal throttles
        throttles += 1
        say(f"\nthrottled ({status}), retrying in {seconds:g} s")

    _last_progress.clear()  # a new run shows its progress from the start
    client = ScarfClient(url, api_key, on_throttle=throttled,
                         on_retry=lambda why, s: say(f"\nno answer ({why}), retrying in {s:.1f} s"))
    name = name or f"replay {source}"
    events: EventProgress | None = None
    uploader: Uploader | None = None
    traj_versions: list[dict[str, Any]] = []
    try:
        map_id, how = _target_map(client, name, config or {}, map_id, resume)
        say(f"map {map_id} ({how})")
        pose_source, skipped = getattr(ds, "pose_source", None), int(getattr(ds, "skipped", 0))
        if pose_source:  # a ROS bag: where the poses come from, and the images left without one
            say(f"{ds.name}: {n} frames, poses from {pose_source}"
                f"{f', {skipped} images without a pose skipped' if skipped else ''}")
        if config and how != "new map":
            say("note: --config applies to new maps only; the existing map keeps its configuration")
        existing = {p.keyframe_id for p in client.get_trajectory(map_id).poses} if how != "new map" else set()
        def on_event(ev: Event) -> None:
            if ev.event == "error":
                say(f"\nserver error event: {ev.data.get('error')}")

        events = EventProgress(client, map_id, on_event)
        uploader = Uploader(client, map_id, concurrency, existing,
                            on_done=None if quiet else lambda done: _progress(done, n, "upload "))
        sent: dict[str, float] = {}
        pacer = Pacer(rate)

        def send_update() -> None:
            assert uploader is not None and trajectory_update is not None
            uploader.drain()  # every frame before --at is in the map
            body, left_out = trajectory_update_body(Path(trajectory_update), sent, loops)
            version = client.put_trajectory_json(map_id, body)
            traj_versions.append({"after_frames": len(sent), "poses": len(body["poses"]),
                                  "loop_closures": len(body["loop_closures"]), "left_out": left_out,
                                  "trajectory_version": version})
            say(f"\ntrajectory update after {len(sent)} frames: {len(body['poses'])} poses, "
                f"{len(body['loop_closures'])} loop closures ({left_out} lines for frames not uploaded yet left "
                f"out) -> trajectory version {version}")

        at = (n if update_at is None else update_at) if trajectory_update is not None else None
        for i in range(n):
            if at is not None and i == at and not traj_versions:
                send_update()
            frame = ds.frame(i)
            parts = keyframe_parts(frame, with_depth=with_depth)
            pacer.wait()
            uploader.submit(frame.keyframe_id, frame.session, parts)
            sent[frame.keyframe_id] = frame.timestamp
        uploader.drain()
        if at is not None and not traj_versions:
            send_update()
        upload_seconds = time.perf_counter() - t0
        client.flush(map_id)
        status = _wait_mapped(client, map_id, events, quiet)
        status = _wait_assembled(client, map_id, events, status, say)

        def dl_progress(done: int, total: int) -> None:
            if not quiet and total:
                _progress_bytes(done, total, "download")

        say("map.ply: assembling and downloading")
        nbytes = client.download_map(map_id, out / "map.ply", progress=dl_progress)
        (out / "trajectory.txt").write_text(client.trajectory_tum(map_id))
        submaps = client.submaps(map_id)
        from scarf_service.io.ply import read_ply

        pts, cols, _ = read_ply(out / "map.ply")
        npts = len(pts)
        from scarf_service.io.preview import render_preview

        render_preview(pts, cols, out / "map.png", title=f"{source}: {npts:,} points")
        extra = {"source": source, "map_bytes": nbytes, "map_points": npts, "seconds": time.perf_counter() - t0,
                 "upload_seconds": upload_seconds, "url": url, "name": name, "concurrency": concurrency,
                 "uploaded": {"new": uploader.new, "already_there": uploader.again, "frames": n},
                 "throttled": throttles, "trajectory_updates": traj_versions,
                 "events": dict(events.counts)}
        if npts:
            extra.update(quality_vs_ground_truth(ds, source, out, n))
        report = write_report(out, status, submaps, extra)
    finally:
        if uploader is not None:
            uploader.close()
        if events is not None:
            events.close()
        client.close()
    return report


def _progress_bytes(done: int, total: int, label: str) -> None:
    """Download progress in MB (a bar on a terminal, quarters otherwise)."""
    mb = 1 << 20
    _progress(min(done // mb + (done == total), total // mb + 1), total // mb + 1, label + " MB")


def _wait_mapped(client: ScarfClient, map_id: str, events: EventProgress, quiet: bool,
                 timeout: float = 1800.0) -> dict[str, Any]:
    """Until the map is idle: the submap bar moves on the stream's submap events; the status is read again on
    each event (and every 5 s without one)."""
    t_end = time.monotonic() + timeout
    while True:
        events.changed.clear()
        st = client.map_status(map_id)
        s = st["submaps"]
        if not quiet and s["total"]:
            _progress(s["done"] + s["failed"], s["total"], "mapping")
        if st["idle"]:
            return st
        if time.monotonic() > t_end:
            raise TimeoutError(f"map {map_id} not idle after {timeout:.0f} s: {st['submaps']}")
        events.changed.wait(5.0)
        time.sleep(0.1)  # events come in bursts: one status read per burst


def _wait_assembled(client: ScarfClient, map_id: str, events: EventProgress, status: dict[str, Any],
                    say: Callable[[str], None], timeout: float = 600.0) -> dict[str, Any]:
    """Until no assemble job of the map is queued or running (the fused map is being pre-built)."""
    def assembling(st: dict[str, Any]) -> bool:
        jobs = st.get("jobs") or {}
        return bool((jobs.get("queued") or {}).get("assemble") or (jobs.get("running") or {}).get("assemble"))

    if not assembling(status):
        return status
    say("assembling the fused map")
    t_end = time.monotonic() + timeout
    while assembling(status) and time.monotonic() < t_end:
        events.changed.wait(1.0)
        events.changed.clear()
        status = client.map_status(map_id)
    return status


def summary(report: dict[str, Any], out: Path) -> str:
    """The lines `scarf replay` prints at the end: map id, keyframe counts, submaps, updates, where the outputs
    are."""
    up, kf, sm = report["uploaded"], report["keyframes"], report["submaps"]
    lines = [f"map id:     {report['map_id']}  ({report.get('name', '')})",
             f"keyframes:  {up['new']} uploaded, {up['already_there']} already there; the map has "
             f"{kf['received']} received, {kf['selected']} selected",
             f"submaps:    {sm['done']} done, {sm['failed']} failed"]
    for u in report.get("trajectory_updates", []):
        lines.append(f"trajectory: update after {u['after_frames']} frames ({u['poses']} poses, "
                     f"{u['loop_closures']} loop closures) -> version {u['trajectory_version']}")
    if report.get("throttled"):
        lines.append(f"throttled:  {report['throttled']} times (503/429, waited as told)")
    lines += [f"time:       {report.get('seconds', 0):.1f} s ({report.get('upload_seconds', 0):.1f} s uploading)",
              f"map:        {out / 'map.ply'}  ({report['map_points']} points)",
              f"trajectory: {out / 'trajectory.txt'}",
              f"report:     {out / 'report.md'}  (preview: {out / 'map.png'})"]
    if report.get("last_error"):
        lines.append(f"last error: {report['last_error']}")
    return "\n".join(lines)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def demo(source: str, *, out: Path, port: int = 0, config: dict[str, Any] | None = None, keep_serving: bool = False,
         with_depth: bool = True, limit: int | None = None) -> int:
    """Start an embedded server on loopback, replay ``source`` through HTTP, write outputs, print paths."""
    import uvicorn

    from scarf_service.config import load_settings
    from scarf_service.http.app import create_app
    from scarf_service.logs import setup_logging

    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    data_dir = out / "data"
    port = port or _free_port()
    settings = load_settings(data_dir=data_dir, host="127.0.0.1", port=port, api_keys=None, api_keys_file=None,
                             redis_url=None, log_level="WARNING")
    setup_logging(settings.log_format, settings.log_level)
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_config=None,
                                           access_log=False))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    while not server.started:
        time.sleep(0.05)
    url = f"http://127.0.0.1:{port}"
    try:
        report = replay(source, url=url, api_key=None, out=out, name=f"demo {source}", config=config,
                        with_depth=with_depth, limit=limit)
    finally:
        if not keep_serving:
            server.should_exit = True
            th.join(15)
    print(f"\nmap:        {out / 'map.ply'}  ({report['map_points']} points)")
    print(f"trajectory: {out / 'trajectory.txt'}")
    print(f"report:     {out / 'report.md'}  (preview: {out / 'map.png'})")
    print(f"data dir:   {data_dir}")
    if keep_serving:
        print(f"viewer:     {url}/viewer?map={report['map_id']}   (Ctrl-C to stop)")
        try:
            while th.is_alive():
                th.join(1)
        except KeyboardInterrupt:
            server.should_exit = True
    else:
        print(f"viewer:     run `.venv/bin/scarf serve --data-dir {data_dir}` and open "
              f"http://127.0.0.1:8000/viewer?map={report['map_id']}")
    return 0 if report["submaps"]["failed"] == 0 and report["map_points"] > 0 else 1


def tmp_data_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="scarf-"))
