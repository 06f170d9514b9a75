"""`scarf replay` (a dataset through a running server's HTTP API) and `scarf demo` (the same against an
embedded server started in-process)."""

from __future__ import annotations

import json
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Sized
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.client import ScarfClient, keyframe_parts
from scarf_service.datasets.loader import load_dataset


def _progress(done: int, total: int, label: str) -> None:
    """A progress bar on a terminal; a line per quarter otherwise (logs, CI)."""
    total = max(total, 1)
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


def quality_vs_ground_truth(ds: Sized, points: np.ndarray, n_frames: int) -> dict[str, Any]:
    """Precision / recall / error (3 cm, the paper's protocol) against the dataset's true surface, when it
    has one (synthetic worlds); {} otherwise."""
    gt = getattr(ds, "gt_surface", lambda: None)()
    if gt is None or not len(points):
        return {}
    from scarf_service.eval.recon import recon_metrics

    res = recon_metrics(points, gt, threshold=0.03)
    return {"quality": {k: v for k, v in res.to_dict().items() if isinstance(v, float | int)},
            "quality_note": f"fused map vs the true surface seen by all {len(ds)} frames "
                            f"({n_frames} uploaded), threshold 3 cm"}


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


def replay(source: str, *, url: str, api_key: str | None, out: str | Path, name: str | None = None,
           config: dict[str, Any] | None = None, with_depth: bool = True, limit: int | None = None,
           quiet: bool = False, map_id: str | None = None, resume: bool = False,
           rate: float | None = None) -> dict[str, Any]:
    """Upload every frame of ``source``, flush, wait until idle, download map.ply + trajectory.txt.

    ``map_id`` / ``resume`` continue an earlier (killed or limited) run in the same map: keyframes already there
    are answered 200 by the server and counted as ``already_there``. ``rate`` paces the uploads (Hz)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(source)
    n = min(len(ds), limit) if limit else len(ds)
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if not quiet:
            sys.stderr.write(msg + "\n")
            sys.stderr.flush()

    def throttled(status: int, seconds: float) -> None:
        say(f"\nthrottled ({status}), retrying in {seconds:g} s")

    client = ScarfClient(url, api_key, on_throttle=throttled)
    name = name or f"replay {source}"
    try:
        map_id, how = _target_map(client, name, config or {}, map_id, resume)
        say(f"map {map_id} ({how})")
        if config and how != "new map":
            say("note: --config applies to new maps only; the existing map keeps its configuration")
        new = again = 0
        pacer = Pacer(rate)
        for i in range(n):
            frame = ds.frame(i)
            pacer.wait()
            code, _ = client.put_keyframe(map_id, frame.keyframe_id, keyframe_parts(frame, with_depth=with_depth))
            new, again = (new + 1, again) if code == 201 else (new, again + 1)
            if not quiet:
                _progress(i + 1, n, "upload ")
        upload_seconds = time.perf_counter() - t0
        client.flush(map_id)

        def prog(st: dict[str, Any]) -> None:
            if not quiet:
                s = st["submaps"]
                _progress(s["done"] + s["failed"], max(s["total"], 1), "mapping")

        status = client.wait_idle(map_id, timeout=1800, progress=prog)
        if not quiet and status["submaps"]["total"] == 0:
            sys.stderr.write("\n")
        nbytes = client.download_map(map_id, out / "map.ply")
        (out / "trajectory.txt").write_text(client.trajectory_tum(map_id))
        submaps = client.submaps(map_id)
        from scarf_service.io.ply import read_ply

        pts, cols, _ = read_ply(out / "map.ply")
        npts = len(pts)
        from scarf_service.io.preview import render_preview

        render_preview(pts, cols, out / "map.png", title=f"{source}: {npts:,} points")
        extra = {"source": source, "map_bytes": nbytes, "map_points": npts, "seconds": time.perf_counter() - t0,
                 "upload_seconds": upload_seconds, "url": url, "name": name,
                 "uploaded": {"new": new, "already_there": again, "frames": n},
                 **quality_vs_ground_truth(ds, pts, n)}
        report = write_report(out, status, submaps, extra)
    finally:
        client.close()
    return report


def summary(report: dict[str, Any], out: Path) -> str:
    """The lines `scarf replay` prints at the end: map id, keyframe counts, submaps, where the outputs are."""
    up, kf, sm = report["uploaded"], report["keyframes"], report["submaps"]
    lines = [f"map id:     {report['map_id']}  ({report.get('name', '')})",
             f"keyframes:  {up['new']} uploaded, {up['already_there']} already there; the map has "
             f"{kf['received']} received, {kf['selected']} selected",
             f"submaps:    {sm['done']} done, {sm['failed']} failed",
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
