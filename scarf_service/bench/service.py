"""`scarf bench service`: the REST API's own figures, with processing queued (no workers run).

One server (`scarf serve`, a subprocess, ``SCARF_EMBEDDED_WORKERS=0`` and a large ``SCARF_MAX_QUEUE_DEPTH`` so that
submap jobs only queue) and a load generator in another process (asyncio streams with pre-built requests, so
that the generator takes little of the CPU the server shares with it):

1. open loop: ``robots`` simulated robots, each with its own map, each uploading a 640x480 JPEG keyframe with
   metadata at ``rate_hz`` for ``duration_s`` on a fixed schedule (latency counted from the scheduled send time,
   so a server that falls behind is not hidden by a waiting client);
2. closed loop: ``concurrency`` clients uploading back to back, to find the largest sustained rate;
3. a trajectory update of ``trajectory_poses`` poses (JSON) accepted;
4. a cached fused map of ``map_points`` points served as ``map.ply``.

Run: ``python -m scarf_service.bench.service [--size small] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from collections.abc import Coroutine
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from scarf_service.bench.server import free_port, start_server, stop_server


@dataclass(frozen=True)
class LoadSize:
    """One benchmark size: simulated robots, the open loop's upload rate per robot (Hz) and length (s), the
    closed loop's length (s) per concurrency level, poses in the trajectory update, points in the map download."""

    robots: int
    rate_hz: float
    duration_s: float
    closed_s: float
    concurrency: tuple[int, ...]
    trajectory_poses: int
    map_points: int


SIZES: dict[str, LoadSize] = {
    "default": LoadSize(robots=50, rate_hz=3.0, duration_s=60.0, closed_s=20.0, concurrency=(8, 16, 32),
                        trajectory_poses=10_000, map_points=1_000_000),
    "small": LoadSize(robots=10, rate_hz=3.0, duration_s=8.0, closed_s=4.0, concurrency=(8,),
                      trajectory_poses=1_000, map_points=100_000),
}
W, H = 640, 480
MAP_CONFIG = {"keyframe_selection": "all", "batch_size": 6}  # every upload selected and batched: the most work


def _images(n: int) -> list[bytes]:
    """``n`` distinct 640x480 JPEGs of a rendered room (the size and texture of a real keyframe)."""
    from PIL import Image

    from scarf_service.datasets.loader import load_dataset
    from scarf_service.io.images import encode_jpeg

    ds = load_dataset(f"synthetic:room?frames={n}&seed=3&depth=none")
    out = []
    for i in range(n):
        im = np.asarray(Image.fromarray(ds.frame(i).image).resize((W, H), Image.Resampling.BILINEAR))
        out.append(encode_jpeg(im, quality=90))
    return out


def _meta(i: int, robot: int, session: str = "default") -> bytes:
    return json.dumps({
        "timestamp": i / 3.0, "session": session,
        "camera": {"model": "pinhole", "width": W, "height": H, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5},
        "pose": {"position": [0.05 * i, 0.01 * robot, 0.0], "orientation_xyzw": [0.0, 0.0, 0.0, 1.0]},
        "depth_scale": 1000}).encode()


def _stats(lat_s: list[float]) -> dict:
    if not lat_s:
        return {"n": 0}
    a = np.asarray(lat_s) * 1e3
    return {"n": len(a), "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2), "p99_ms": round(float(np.percentile(a, 99)), 2),
            "max_ms": round(float(a.max()), 2)}


# -- load generator (its own process) ----------------------------------------------------------------------
BOUNDARY = "scarfbenchboundary7MA4YWxkTrZu0gW"


def _multipart(meta: bytes, image: bytes) -> bytes:
    """The upload body, built once per request without an encoder (keeps the generator's CPU low)."""
    return b"".join([
        f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"meta\"\r\n"
        "Content-Type: application/json\r\n\r\n".encode(), meta,
        f"\r\n--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"image.jpg\"\r\n"
        "Content-Type: image/jpeg\r\n\r\n".encode(), image, f"\r\n--{BOUNDARY}--\r\n".encode()])


CONTENT_TYPE = f"multipart/form-data; boundary={BOUNDARY}"


class _Connection:
    """A minimal HTTP/1.1 keep-alive client over asyncio streams: a request is two writes, a response one
    header read and one body read. The load generator shares the cores with the server, so it must cost
    little CPU per request (httpx costs about 1 ms of CPU per upload; this about 0.1 ms)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, path: str, body: bytes, content_type: str, timeout: float) -> int:
        """Send one request and read its response; returns the status code (0: no answer within ``timeout``
        or the connection failed, after which the next request opens a new connection)."""
        try:
            return await asyncio.wait_for(self._request(method, path, body, content_type), timeout)
        except (TimeoutError, OSError, asyncio.IncompleteReadError, ValueError):
            self.close()
            return 0

    async def _request(self, method: str, path: str, body: bytes, content_type: str) -> int:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        self.writer.write(f"{method} {path} HTTP/1.1\r\nhost: {self.host}:{self.port}\r\n"
                          f"content-type: {content_type}\r\ncontent-length: {len(body)}\r\n\r\n".encode())
        self.writer.write(body)
        await self.writer.drain()
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        fields = dict(ln.lower().split(": ", 1) for ln in lines[1:] if ": " in ln)
        if "chunked" in fields.get("transfer-encoding", ""):
            raise ValueError("chunked responses are not expected here")
        await self.reader.readexactly(int(fields.get("content-length", "0")))
        if fields.get("connection") == "close":
            self.close()
        return status

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


def _host_port(url: str) -> tuple[str, int]:
    hostport = url.split("://", 1)[1].rstrip("/")
    host, port = hostport.rsplit(":", 1)
    return host, int(port)


async def _open_loop(url: str, maps: list[str], images: list[bytes], rate_hz: float, duration_s: float,
                     urls: list[str] | None = None, sessions: bool = False) -> dict:
    """Each robot sends on a fixed timetable over its own connection; latency is counted from the scheduled
    send time, so a late answer also delays (and is charged to) the uploads queued behind it. ``urls``: robot r
    talks to ``urls[r % len(urls)]`` (several API processes); ``sessions``: each robot is its own SLAM session
    (robots sharing one map)."""
    addrs = [_host_port(u) for u in (urls or [url])]
    samples: list[tuple[float, float, int]] = []  # (scheduled send time from the start s, latency s, status)
    t0 = time.perf_counter() + 0.5
    n_each = int(duration_s * rate_hz)

    async def robot(r: int) -> None:
        conn = _Connection(*addrs[r % len(addrs)])
        session = f"robot-{r:02d}" if sessions else "default"
        for i in range(n_each):
            due = t0 + (i + r / len(maps)) / rate_hz  # robots evenly staggered within each period
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            body = _multipart(_meta(i, r, session), images[(r + i) % len(images)])
            code = await conn.request("PUT", f"/v1/maps/{maps[r]}/keyframes/r{r:02d}-{i:05d}", body, CONTENT_TYPE,
                                      timeout=60)
            samples.append((due - t0, time.perf_counter() - due, code))
        conn.close()

    lag = {"max_s": 0.0}

    async def watch_lag() -> None:
        """How late this generator's own event loop wakes up (a late generator would inflate the latencies)."""
        while time.perf_counter() < t0 + duration_s:
            t = time.perf_counter()
            await asyncio.sleep(0.005)
            lag["max_s"] = max(lag["max_s"], time.perf_counter() - t - 0.005)

    await asyncio.gather(watch_lag(), *(robot(r) for r in range(len(maps))))
    wall = time.perf_counter() - t0
    codes: dict[int, int] = {}
    for _, _, c in samples:
        codes[c] = codes.get(c, 0) + 1
    samples.sort()
    return {"offered_per_s": round(len(maps) * rate_hz, 1), "sent": len(samples), "codes": codes,
            "achieved_per_s": round(len(samples) / wall, 1), "wall_s": round(wall, 1),
            "latency": _stats([lat for _, lat, _ in samples]),
            "generator_max_lag_ms": round(lag["max_s"] * 1e3, 1), "timeline": _timeline(samples, window_s=2.0)}


def _timeline(samples: list[tuple[float, float, int]], window_s: float) -> list[dict]:
    """Latency percentiles per ``window_s`` of scheduled send time (for the plot)."""
    if not samples:
        return []
    t = np.asarray([s[0] for s in samples])
    lat = np.asarray([s[1] for s in samples]) * 1e3
    out = []
    for k in range(int(t.max() // window_s) + 1):
        sel = lat[(t >= k * window_s) & (t < (k + 1) * window_s)]
        if sel.size:
            out.append({"t_s": round(k * window_s, 1), "n": int(sel.size),
                        "p50_ms": round(float(np.percentile(sel, 50)), 2),
                        "p99_ms": round(float(np.percentile(sel, 99)), 2), "max_ms": round(float(sel.max()), 2)})
    return out


async def _closed_loop(url: str, maps: list[str], images: list[bytes], concurrency: int, seconds: float,
                       tag: str, urls: list[str] | None = None, sessions: bool = False) -> dict:
    addrs = [_host_port(u) for u in (urls or [url])]
    lat: list[float] = []
    codes: dict[int, int] = {}
    t_end = time.perf_counter() + seconds

    async def client(k: int) -> None:
        conn = _Connection(*addrs[k % len(addrs)])
        session = f"client-{k:02d}" if sessions else "default"
        i = 0
        while time.perf_counter() < t_end:
            body = _multipart(_meta(i, k, session), images[(k + i) % len(images)])
            t = time.perf_counter()
            code = await conn.request("PUT", f"/v1/maps/{maps[k % len(maps)]}/keyframes/{tag}-{k:02d}-{i:05d}", body,
                                      CONTENT_TYPE, timeout=30)
            lat.append(time.perf_counter() - t)
            codes[code] = codes.get(code, 0) + 1
            i += 1
        conn.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(client(k) for k in range(concurrency)))
    wall = time.perf_counter() - t0
    return {"concurrency": concurrency, "uploads": len(lat), "codes": codes,
            "per_s": round(codes.get(201, 0) / wall, 1), "latency": _stats(lat)}


def _run(coro: Coroutine[Any, Any, dict[str, Any]]) -> dict[str, Any]:
    """Run ``coro`` to completion on uvloop (asyncio's loop without it)."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop comes with uvicorn[standard]
        return asyncio.run(coro)
    return uvloop.run(coro)


def _generator(conn: Connection, url: str, task: str, kw: dict[str, Any]) -> None:
    """The load generator process: runs one loop (``task`` \"open\" or \"closed\") and sends its figures to ``conn``."""
    images = _images(8)
    fn = _open_loop if task == "open" else _closed_loop
    t0 = os.times()
    res = _run(fn(url, images=images, **kw))
    t1 = os.times()
    n = res.get("sent", res.get("uploads", 0))
    if n:  # what the generator itself cost: it shares the cores with the server
        res["generator_cpu_ms_per_upload"] = round((t1.user + t1.system - t0.user - t0.system) / n * 1e3, 3)
    conn.send(res)
    conn.close()


def _in_generator_process(url: str, task: str, **kw: object) -> dict:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_generator, args=(child, url, task, kw))
    p.start()
    child.close()
    try:
        out = parent.recv()
    except EOFError:
        p.join(5)
        raise RuntimeError(f"the load generator died (exit code {p.exitcode})") from None
    p.join(30)
    return out


def _stat_cpu_seconds(stat: Path) -> float | None:
    """User + system CPU seconds in a ``/proc`` ``stat`` file (a process's or a thread's); None when unreadable."""
    try:
        fields = stat.read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``; None elsewhere)."""
    return _stat_cpu_seconds(Path(f"/proc/{pid}/stat"))


# -- setup shortcuts for the trajectory and download figures ------------------------------------------------
def _populate_keyframes(data_dir: Path, tenant: str, map_id: str, n: int) -> list[tuple[str, float]]:
    """Store ``n`` keyframe records through the repository (what an upload stores, minus the image):
    uploading 10 000 keyframes through HTTP first would take minutes and is measured above anyway."""
    from concurrent.futures import ThreadPoolExecutor

    from scarf_service.storage.local import LocalStorage
    from scarf_service.storage.records import CameraRecord, KeyframeRecord
    from scarf_service.storage.repository import MapRepository

    repo = MapRepository(LocalStorage(data_dir))
    camera = CameraRecord(model="pinhole", width=W, height=H, fx=525.0, fy=525.0, cx=319.5, cy=239.5)
    ids = [(f"kf-{i:06d}", i / 30.0) for i in range(n)]

    def put(item: tuple[str, float]) -> None:
        kf, ts = item
        repo.put_keyframe(tenant, map_id, KeyframeRecord(
            keyframe_id=kf, timestamp=ts, camera=camera, position=[0.01 * ts, 0, 0], orientation_xyzw=[0, 0, 0, 1],
            image_ext="jpg", content_hash=kf, received_at=time.time(), selected=True, reason="bench"))

    with ThreadPoolExecutor(16) as ex:
        list(ex.map(put, ids))
    return ids


def _trajectory_update(url: str, data_dir: Path, n: int, repeats: int = 5) -> dict:
    c = httpx.Client(base_url=url, timeout=120)
    m = c.post("/v1/maps", json={"name": "trajectory-bench"}).json()["map_id"]
    ids = _populate_keyframes(data_dir, "default", m, n)
    times = []
    for k in range(repeats):
        body = {"poses": [{"keyframe_id": kf, "position": [0.01 * ts, 0.001 * k, 0.0],
                           "orientation_xyzw": [0.0, 0.0, 0.0, 1.0]} for kf, ts in ids]}
        payload = json.dumps(body).encode()
        t = time.perf_counter()
        r = c.put(f"/v1/maps/{m}/trajectory", content=payload, headers={"content-type": "application/json"})
        times.append(time.perf_counter() - t)
        assert r.status_code == 202, r.text[:300]
    c.close()
    a = np.asarray(times) * 1e3
    return {"poses": n, "repeats": repeats, "median_ms": round(float(np.median(a)), 1),
            "max_ms": round(float(a.max()), 1)}


def _map_download(url: str, data_dir: Path, n_points: int, repeats: int = 5) -> dict:
    from scarf_service.io.ply import ply_bytes
    from scarf_service.storage.local import LocalStorage
    from scarf_service.storage.repository import MapRepository

    repo = MapRepository(LocalStorage(data_dir))
    c = httpx.Client(base_url=url, timeout=120)
    m = c.post("/v1/maps", json={"name": "download-bench"}).json()["map_id"]
    query = {"voxel_size": 0.02, "confidence_percentile": 25}
    assert c.get(f"/v1/maps/{m}/map.ply", params=query).status_code == 200  # the (empty) map is assembled, cached
    cached = [n for n in repo.cached_files("default", m) if n.endswith(".ply")]
    assert len(cached) == 1, cached
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5, 5, (n_points, 3)).astype(np.float32)
    data = ply_bytes(pts, rng.integers(0, 255, (n_points, 3), dtype=np.uint8), rng.random(n_points, dtype=np.float32))
    # the cached fused map of this version is now an n-point map
    repo.storage.put_bytes(repo.cache_key("default", m, cached[0]), data)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        r = c.get(f"/v1/maps/{m}/map.ply", params=query)
        times.append(time.perf_counter() - t)
        assert r.status_code == 200 and len(r.content) == len(data)
    c.close()
    a = np.asarray(times) * 1e3
    return {"points": n_points, "bytes": len(data), "median_ms": round(float(np.median(a)), 1),
            "max_ms": round(float(a.max()), 1)}


# -- the benchmark -----------------------------------------------------------------------------------------
def bench_service(size: str = "default", data_dir: Path | None = None, out: Path | None = None,
                  fleet: bool | None = None) -> dict:
    """Run the four measurements against one fresh server; returns the figures (see the module docstring).
    With ``out``, the open loop's latency over time is drawn in ``out/service_latency.png``. ``fleet`` (default:
    for the default size only): the fleet matrix too (``bench_fleet``, ``res["fleet"]``)."""
    p = SIZES[size]
    tmp = tempfile.TemporaryDirectory(prefix="scarf-bench-service-") if data_dir is None else None
    root = Path(tmp.name) if tmp is not None else Path(data_dir or ".")  # data_dir is set when tmp is None
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_server(root, port, SCARF_MAX_QUEUE_DEPTH="1000000000")
    try:
        with httpx.Client(base_url=url, timeout=30) as c:
            maps = [c.post("/v1/maps", json={"name": f"robot-{r:02d}", "config": MAP_CONFIG}).json()["map_id"]
                    for r in range(p.robots)]
        res: dict = {"size": size, "cpus": os.cpu_count(), "image": f"{W}x{H} JPEG",
                     "loadavg_1m_before": round(os.getloadavg()[0], 2)}
        cpu0 = _cpu_seconds(proc.pid)
        res["open_loop"] = _in_generator_process(url, "open", maps=maps, rate_hz=p.rate_hz,
                                                 duration_s=p.duration_s)
        cpu1 = _cpu_seconds(proc.pid)
        if cpu0 is not None and cpu1 is not None:
            res["open_loop"]["server_cpu_ms_per_upload"] = round((cpu1 - cpu0) / res["open_loop"]["sent"] * 1e3, 2)
        with httpx.Client(base_url=url, timeout=30) as c:
            received = sum(c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] for m in maps)
            res["open_loop"]["stored"] = received
            res["queued_jobs"] = sum(int(float(ln.split()[-1])) for ln in c.get("/metrics").text.splitlines()
                                     if ln.startswith("scarf_queue_depth{"))
        res["closed_loop"] = [_in_generator_process(url, "closed", maps=maps, concurrency=k, seconds=p.closed_s,
                                                    tag=f"c{k}") for k in p.concurrency]
        res["max_closed_loop_per_s"] = max(r["per_s"] for r in res["closed_loop"])
        res["trajectory_update"] = _trajectory_update(url, root, p.trajectory_poses)
        res["map_download"] = _map_download(url, root, p.map_points)
        res["loadavg_1m_after"] = round(os.getloadavg()[0], 2)
    finally:
        stop_server(proc)
        if tmp:
            tmp.cleanup()
    if out is not None:
        from scarf_service.bench.plots import latency_timeline

        ol = res["open_loop"]
        latency_timeline(Path(out) / "service_latency.png", ol["timeline"],
                         targets={"p50 target": 20.0, "p99 target": 100.0},
                         title=f"{ol['offered_per_s']:.0f} uploads/s offered by {p.robots} robots: latency per 2 s")
    if fleet if fleet is not None else size == "default":
        res["fleet"] = bench_fleet(size, out=out)
    return res


def markdown(res: dict) -> str:
    """The result as the table of docs/benchmarks.md."""
    ol = res["open_loop"]
    lat = ol["latency"]
    rows = [
        "| figure | target | measured |", "|---|---|---|",
        f"| open loop: {ol['offered_per_s']:.0f} uploads/s offered, stored | all {ol['sent']} | {ol['stored']} "
        f"(codes {ol['codes']}) |",
        f"| open loop: upload latency p50 | ≤ 20 ms | {lat['p50_ms']} ms |",
        f"| open loop: upload latency p99 | ≤ 100 ms | {lat['p99_ms']} ms (p95 {lat['p95_ms']}, max {lat['max_ms']}) |",
        f"| open loop: CPU per upload, server; generator (its own worst lag) | - | "
        f"{ol.get('server_cpu_ms_per_upload', '-')} ms; {ol.get('generator_cpu_ms_per_upload', '-')} ms "
        f"({ol.get('generator_max_lag_ms', '-')} ms) |",
        f"| closed loop: max sustained uploads/s | - | {res['max_closed_loop_per_s']} "
        + "(" + ", ".join(f"{r['concurrency']} clients: {r['per_s']}/s p50 {r['latency']['p50_ms']} ms"
                          for r in res["closed_loop"]) + ") |",
        f"| trajectory update, {res['trajectory_update']['poses']} poses | ≤ 200 ms | "
        f"{res['trajectory_update']['median_ms']} ms median, {res['trajectory_update']['max_ms']} ms max |",
        f"| cached map.ply, {res['map_download']['points']} points ({res['map_download']['bytes'] / 1e6:.1f} MB) | "
        f"≤ 1 s | {res['map_download']['median_ms']} ms median, {res['map_download']['max_ms']} ms max |",
    ]
    fleet = "\n" + fleet_markdown(res["fleet"]) if "fleet" in res else ""
    return "\n".join(rows) + "\n" + fleet


# -- fleet ingest (issue 15): {50 maps, 1 shared map} x {embedded, distributed}, two API processes ----------
@dataclass(frozen=True)
class FleetSize:
    """The fleet matrix: robots at ``rate_hz`` for ``duration_s`` per cell, the closed loops' length and clients."""

    robots: int
    rate_hz: float
    duration_s: float
    closed_s: float
    clients: int


FLEET_SIZES: dict[str, FleetSize] = {
    "default": FleetSize(robots=50, rate_hz=3.0, duration_s=60.0, closed_s=20.0, clients=32),
    "small": FleetSize(robots=10, rate_hz=3.0, duration_s=4.0, closed_s=2.0, clients=8),
}


class PrivateRedis:
    """A ``redis-server`` of this benchmark's own on a free port (no persistence); stopped by ``stop``."""

    def __init__(self, folder: Path) -> None:
        import shutil
        import subprocess

        if shutil.which("redis-server") is None:
            raise RuntimeError("redis-server is not installed: the distributed cells need it")
        self.port = free_port()
        self.proc = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(self.port), "--dir",
                                      str(folder), "--save", "", "--appendonly", "no"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        import redis

        t_end = time.monotonic() + 10
        while True:
            try:
                if redis.Redis(port=self.port).ping():
                    return
            except redis.RedisError:
                if time.monotonic() > t_end:
                    self.stop()
                    raise RuntimeError("redis-server did not answer") from None
                time.sleep(0.05)

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def _busy_loop() -> None:  # pragma: no cover - a CPU hog beside the server
    while True:
        pass


def _thread_cpu_seconds(pid: int, prefix: str) -> float:
    """User + system CPU seconds so far of the live threads of process ``pid`` whose OS name starts with
    ``prefix`` (``/proc/<pid>/task``: the embedded workers are ``scarf-worker-N``, and so are the OpenMP threads
    they start); 0 where there are none or no ``/proc``."""
    total = 0.0
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            if not (task / "comm").read_text().startswith(prefix):
                continue
        except OSError:
            continue
        total += _stat_cpu_seconds(task / "stat") or 0.0
    return total


def _fleet_cell(p: FleetSize, mode: str, shared: bool, apis: int, closed: bool, workers: int,
                env: dict[str, str]) -> dict:
    """One cell: fresh data directory and server(s) (``apis`` of them on it), ``p.robots`` robots into one map
    (each its own session) or each into its own map, open loop; then optionally a closed loop into the map.
    ``workers`` > 0: the embedded workers map the submaps the uploads complete meanwhile (the default
    deployment), and their threads' CPU is reported apart from the upload path's."""
    with tempfile.TemporaryDirectory(prefix="scarf-bench-fleet-") as tmp:
        root = Path(tmp)
        rds = PrivateRedis(root) if mode == "distributed" else None
        extra = {**env, "SCARF_MAX_QUEUE_DEPTH": "1000000000", "SCARF_EMBEDDED_WORKERS": str(workers)}
        if rds is not None:
            extra["SCARF_REDIS_URL"] = rds.url
        procs: list[Any] = []
        urls: list[str] = []
        try:
            for _ in range(apis):
                port = free_port()
                procs.append(start_server(root / "data", port, timeout_s=90, **extra))
                urls.append(f"http://127.0.0.1:{port}")
            with httpx.Client(base_url=urls[0], timeout=30) as c:
                n_maps = 1 if shared else p.robots
                made = [c.post("/v1/maps", json={"name": f"fleet-{r:02d}", "config": MAP_CONFIG}).json()["map_id"]
                        for r in range(n_maps)]
            maps = made * p.robots if shared else made
            res: dict[str, Any] = {"mode": mode, "maps": 1 if shared else p.robots, "apis": apis,
                                   "workers": workers, "loadavg_1m_before": round(os.getloadavg()[0], 2)}
            cpu0 = [_cpu_seconds(pr.pid) or 0.0 for pr in procs]
            w0 = sum(_thread_cpu_seconds(pr.pid, "scarf-worker") for pr in procs)
            ol = _in_generator_process(urls[0], "open", maps=maps, rate_hz=p.rate_hz, duration_s=p.duration_s,
                                       urls=urls, sessions=shared)
            cpu1 = [_cpu_seconds(pr.pid) or 0.0 for pr in procs]
            w1 = sum(_thread_cpu_seconds(pr.pid, "scarf-worker") for pr in procs)
            sent = max(1, ol["sent"])
            # the process's CPU but the workers' threads: the upload path (HTTP, storage, selection, metrics)
            ol["server_cpu_ms_per_upload"] = round((sum(cpu1) - sum(cpu0) - (w1 - w0)) / sent * 1e3, 2)
            ol["worker_cpu_s"] = round(w1 - w0, 2)
            with httpx.Client(base_url=urls[-1], timeout=30) as c:
                ol["stored"] = sum(c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] for m in made)
            res["open_loop"] = ol
            if closed:
                res["closed_loop"] = _in_generator_process(urls[0], "closed", maps=[made[0]], concurrency=p.clients,
                                                           seconds=p.closed_s, tag="c", urls=urls, sessions=True)
                with httpx.Client(base_url=urls[-1], timeout=30) as c:
                    st = c.get(f"/v1/maps/{made[0]}").json()
                res["closed_loop"]["stored_total"] = st["keyframes"]["received"]
            res["loadavg_1m_after"] = round(os.getloadavg()[0], 2)
            return res
        finally:
            for pr in procs:
                stop_server(pr)
            if rds is not None:
                rds.stop()


FLEET_CELLS = [  # (mode, one shared map, API processes, closed loop too, embedded workers mapping meanwhile)
    ("embedded", False, 1, False, 0), ("embedded", True, 1, True, 0),
    ("distributed", False, 1, False, 0), ("distributed", True, 1, True, 0),
    ("distributed", True, 2, True, 0), ("embedded", True, 1, False, 1),
]


def cell_name(mode: str, shared: bool, apis: int, workers: int = 0) -> str:
    """A cell's short name for ``--cells``: ``embedded-50maps``, ``embedded-1map``, ``distributed-1map-2apis``,
    ``embedded-1map-workers`` (the default deployment: its worker maps while the robots upload)."""
    return f"{mode}-{'1map' if shared else '50maps'}" + (f"-{apis}apis" if apis > 1 else "") + \
        ("-workers" if workers else "")


def _cell_name(cell: tuple[str, bool, int, bool, int]) -> str:
    """The ``cell_name`` of a ``FLEET_CELLS`` entry."""
    mode, shared, apis, _, workers = cell
    return cell_name(mode, shared, apis, workers)


def bench_fleet(size: str = "default", server_src: str | None = None, busy: int = 0,
                out: Path | None = None, duration_s: float | None = None, cells: list[str] | None = None) -> dict:
    """The fleet matrix (``FLEET_CELLS``) with ``busy`` CPU-bound processes running beside the server(s);
    ``server_src``: a checkout whose ``scarf_service`` the servers run (a before/after comparison);
    ``duration_s``: the open loop's length instead of the size's; ``cells``: only these (``cell_name``)."""
    chosen = [c for c in FLEET_CELLS if cells is None or _cell_name(c) in cells]
    if not chosen:
        raise ValueError(f"no such cells {cells}; known: {[_cell_name(c) for c in FLEET_CELLS]}")
    p = FLEET_SIZES[size]
    if duration_s:
        p = FleetSize(p.robots, p.rate_hz, duration_s, p.closed_s, p.clients)
    env = {"PYTHONPATH": server_src} if server_src else {}
    ctx = mp.get_context("spawn")
    hogs = [ctx.Process(target=_busy_loop, daemon=True) for _ in range(busy)]
    for h in hogs:
        h.start()
    try:
        results = [_fleet_cell(p, *cell, env=env) for cell in chosen]
    finally:
        for h in hogs:
            h.terminate()
            h.join(5)
    res = {"size": size, "robots": p.robots, "rate_hz": p.rate_hz, "duration_s": p.duration_s, "busy": busy,
           "server_src": server_src or "this checkout", "cpus": os.cpu_count(), "cells": results}
    if out is not None:
        from scarf_service.bench.plots import latency_timeline

        for c in results:
            if c["maps"] == 1 and c["apis"] == 1:
                tag = "_workers" if c.get("workers") else ""
                latency_timeline(Path(out) / f"fleet_{c['mode']}_one_map{tag}_busy{busy}.png",
                                 c["open_loop"]["timeline"],
                                 targets={"p50 target": 20.0, "p99 target": 100.0},
                                 title=f"{p.robots} robots x {p.rate_hz:g} Hz into ONE map ({c['mode']}"
                                       f"{', its worker mapping' if c.get('workers') else ''}, {busy} CPU hogs): "
                                       "latency per 2 s")
    return res


def fleet_markdown(res: dict) -> str:
    """The fleet matrix as a table."""
    rows = ["| cell | offered/s | stored / sent (codes) | p50 ms | p99 ms | max ms | server CPU ms/upload | "
            "closed loop into the map: uploads/s (p50 ms) | load avg |", "|---|---|---|---|---|---|---|---|---|"]
    for c in res["cells"]:
        ol = c["open_loop"]
        lat = ol["latency"]
        name = f"{c['mode']}, {'1 shared map' if c['maps'] == 1 else str(c['maps']) + ' maps'}" + \
            (f", {c['apis']} API processes" if c["apis"] > 1 else "") + \
            (f", {c['workers']} worker mapping ({ol.get('worker_cpu_s')} s CPU)" if c.get("workers") else "")
        cl = c.get("closed_loop")
        closed = f"{cl['per_s']} ({cl['latency']['p50_ms']})" if cl else "-"
        rows.append(f"| {name} | {ol['offered_per_s']:.0f} | {ol['stored']} / {ol['sent']} ({ol['codes']}) | "
                    f"{lat.get('p50_ms')} | {lat.get('p99_ms')} | {lat.get('max_ms')} | "
                    f"{ol['server_cpu_ms_per_upload']} | {closed} | "
                    f"{c['loadavg_1m_before']} → {c['loadavg_1m_after']} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=sorted(SIZES), default="default")
    ap.add_argument("--json", help="write the result JSON here")
    ap.add_argument("--fleet", action="store_true", help="the fleet matrix (issue 15) instead of the figures above")
    ap.add_argument("--busy", type=int, default=0, help="fleet: CPU-bound processes beside the server")
    ap.add_argument("--server-src", help="fleet: run the servers from this checkout (PYTHONPATH), e.g. a baseline")
    ap.add_argument("--out", help="fleet: folder for the latency plots")
    ap.add_argument("--duration", type=float, help="fleet: open-loop seconds per cell (default: the size's)")
    ap.add_argument("--cells", help="fleet: only these cells, comma-separated: " +
                    ", ".join(_cell_name(c) for c in FLEET_CELLS))
    args = ap.parse_args(argv)
    if args.fleet:
        fres = bench_fleet(args.size, args.server_src, args.busy, Path(args.out) if args.out else None,
                           args.duration, args.cells.split(",") if args.cells else None)
        print(json.dumps(fres, indent=2))
        print(fleet_markdown(fres))
        if args.json:
            Path(args.json).write_text(json.dumps(fres, indent=2) + "\n")
        return 0
    res = bench_service(args.size)
    print(json.dumps(res, indent=2))
    print(markdown(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
