"""`scarf bench throughput`: submaps per minute with 1, 2 and 4 `scarf worker` processes, and the queue's
own overhead per job (enqueue -> start).

For each worker count: a private Redis server (``redis-server`` on a free loopback port), one API
(`scarf serve`, distributed mode), a fresh data directory; one synthetic sequence is uploaded with
sensor depth and flushed (its jobs queue), then N workers start (all job kinds, ``OMP_NUM_THREADS=1``
each) and the clock runs from the moment all of them poll Redis until every submap is done; the
serial tail after it (the final whole-map optimization and the fused map) is reported apart.
Then, with the workers idle, ``overhead_jobs`` no-op jobs are enqueued one at a time and the workers'
own enqueue->start times are read back from Redis (p50, p99).

Run: ``python -m scarf_service.bench.throughput [--size small] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from scarf_service.bench.server import free_port

SIZES = {
    "default": {"frames": 49, "overhead_jobs": 200},
    "small": {"frames": 25, "overhead_jobs": 50},
}
MAP_CONFIG = {"processing_resolution": 252, "keyframe_selection": "all", "batch_size": 4}
SOURCE = "synthetic:room?frames={frames}&seed=1"


class _Stack:
    """redis-server + API + workers as subprocesses, stopped (by pid) on exit."""

    def __init__(self, root: Path) -> None:
        if shutil.which("redis-server") is None:
            raise RuntimeError("the throughput benchmark needs redis-server on PATH")
        self.root = root
        self.redis_port = free_port()
        self.redis_url = f"redis://127.0.0.1:{self.redis_port}/0"
        (root / "redis").mkdir(parents=True)
        pidfile = root / "redis" / "redis.pid"
        subprocess.run(["redis-server", "--bind", "127.0.0.1", "--port", str(self.redis_port), "--dir",
                        str(root / "redis"), "--appendonly", "yes", "--save", "", "--daemonize", "yes",
                        "--pidfile", str(pidfile), "--logfile", str(root / "redis" / "log")], check=True)
        self._wait(lambda: pidfile.exists() and self._redis_ok(), "redis-server")
        self.redis_pid = int(pidfile.read_text())
        env = {k: v for k, v in os.environ.items() if not k.startswith("SCARF_")}
        env.update({"SCARF_REDIS_URL": self.redis_url, "SCARF_DATA_DIR": str(root / "data"),
                    "SCARF_LOG_LEVEL": "WARNING", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
        cmd = [sys.executable, "-m", "scarf_service.cli"]
        self.port = free_port()
        self.procs = [subprocess.Popen([*cmd, "serve", "--port", str(self.port)], env=env,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        self.url = f"http://127.0.0.1:{self.port}"
        self._cmd, self._env = cmd, env
        self._wait(self._api_ok, "scarf serve")

    def start_workers(self, n: int) -> None:
        """Start ``n`` workers and wait until every one has polled Redis (is consuming)."""
        self.procs += [subprocess.Popen([*self._cmd, "worker"], env=self._env, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL) for _ in range(n)]
        self._wait(lambda: self._n_heartbeats() >= n, "scarf worker")

    def _redis_ok(self) -> bool:
        import redis

        try:
            return bool(redis.Redis.from_url(self.redis_url).ping())
        except redis.RedisError:
            return False

    def _api_ok(self) -> bool:
        import httpx

        try:
            return httpx.get(self.url + "/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def _n_heartbeats(self) -> int:
        import redis

        n = redis.Redis.from_url(self.redis_url).zcard("scarf:q:__heartbeats__")
        if not isinstance(n, int):  # redis-py types its replies for the sync and async clients alike
            raise TypeError(f"ZCARD returned {type(n).__name__}, expected int")
        return n

    @staticmethod
    def _wait(pred: Callable[[], bool], what: str, timeout: float = 90) -> None:
        """Poll ``pred`` every 0.1 s until it holds; RuntimeError naming ``what`` after ``timeout`` seconds."""
        t_end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > t_end:
                raise RuntimeError(f"{what} did not start")
            time.sleep(0.1)

    def close(self) -> None:
        for p in self.procs:
            p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.redis_pid, signal.SIGTERM)
            t_end = time.monotonic() + 15
            while time.monotonic() < t_end:  # until it is gone (it flushes its append-only file first)
                os.kill(self.redis_pid, 0)
                time.sleep(0.05)


def _one(n_workers: int, frames: int, overhead_jobs: int) -> dict:
    from scarf_service.client import ScarfClient
    from scarf_service.datasets.loader import load_dataset
    from scarf_service.jobs.kinds import ASSEMBLE
    from scarf_service.jobs.queue import Job
    from scarf_service.jobs.redis_queue import RedisQueue

    ds = load_dataset(SOURCE.format(frames=frames))
    with tempfile.TemporaryDirectory(prefix="scarf-bench-throughput-", ignore_cleanup_errors=True) as tmp:
        stack = _Stack(Path(tmp))
        try:
            client = ScarfClient(stack.url, timeout=120)
            m = client.create_map("throughput", MAP_CONFIG)
            for i in range(frames):  # everything queued first: the workers' rate, not the uploads', is measured
                client.upload(m["map_id"], ds.frame(i))
            client.flush(m["map_id"])
            stack.start_workers(n_workers)
            t0 = time.perf_counter()
            n0 = client.map_status(m["map_id"])["submaps"]["done"]
            while True:
                st = client.map_status(m["map_id"])
                if st["submaps"]["done"] + st["submaps"]["failed"] == st["submaps"]["total"]:
                    break
                time.sleep(0.05)
            t1 = time.perf_counter()
            st = client.wait_idle(m["map_id"], timeout=3600, poll=0.05)
            t2 = time.perf_counter()
            seconds, tail = t1 - t0, t2 - t1
            n_sub = st["submaps"]["done"]
            q = RedisQueue(stack.redis_url)
            stats = q.stats()
            # queue overhead: no-op jobs (a map that does not exist) one at a time on idle workers
            q.client.delete("scarf:waits")
            for _ in range(overhead_jobs):
                q.enqueue(Job(kind=ASSEMBLE, tenant="bench", map_id="m-none"))
                while q.busy_maps():
                    time.sleep(0.002)
            waits = np.array([w for _, w in q.waits()]) * 1e3
            client.close()
        finally:
            stack.close()
    kinds = ("depth", "submap", "map", "assemble")
    return {
        "workers": n_workers, "frames": frames, "submaps": n_sub, "submaps_timed": n_sub - n0,
        "seconds": round(seconds, 2), "submaps_per_min": round(60.0 * (n_sub - n0) / seconds, 1),
        "tail_seconds": round(tail, 2),
        "failed": st["submaps"]["failed"],
        "job_seconds_mean": {k: round(stats.get(f"{k}:seconds", 0.0) / max(1.0, stats.get(f"{k}:done", 0.0)), 3)
                             for k in kinds},
        "jobs": {k: int(stats.get(f"{k}:done", 0)) for k in kinds},
        "overhead_ms": {"n": len(waits), "p50": round(float(np.percentile(waits, 50)), 1),
                        "p99": round(float(np.percentile(waits, 99)), 1)},
    }


def bench_throughput(workers: tuple[int, ...] = (1, 2, 4), size: str = "default") -> dict:
    """Submaps per minute and enqueue->start overhead for each worker count. Returns the raw results."""
    cfg = SIZES[size]
    rows = [_one(n, cfg["frames"], cfg["overhead_jobs"]) for n in workers]
    return {"size": size, "cpu_count": os.cpu_count(), "config": MAP_CONFIG,
            "source": SOURCE.format(frames=cfg["frames"]), "rows": rows}


def markdown(res: dict) -> str:
    """The results as the table of ``docs/benchmarks.md``."""
    lines = [f"Sequence `{res['source']}` (sensor depth), map config `{json.dumps(res['config'])}`, "
             f"{res['cpu_count']} CPU cores; one API process and N `scarf worker` processes (all kinds, one job at "
             "a time each, `OMP_NUM_THREADS=1`), private Redis with append-only persistence.", "",
             "| workers | submaps timed | seconds | submaps/min | speed-up | then: final optimization + fused map, s "
             "| mean job s (depth / submap / map / assemble) | overhead p50 ms | overhead p99 ms |",
             "|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    base = res["rows"][0]["submaps_per_min"] if res["rows"] else 1.0
    for r in res["rows"]:
        js = r["job_seconds_mean"]
        jobs = " / ".join(f"{js[k]:.2f}" for k in ("depth", "submap", "map", "assemble"))
        rate = r["submaps_per_min"]
        lines.append(f"| {r['workers']} | {r['submaps_timed']} | {r['seconds']:.1f} | {rate:.1f} | "
                     f"{rate / base:.2f}x | {r['tail_seconds']:.1f} | {jobs} | {r['overhead_ms']['p50']:.1f} | "
                     f"{r['overhead_ms']['p99']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", choices=sorted(SIZES), default="default")
    p.add_argument("--workers", default="1,2,4", help="comma list of worker counts")
    p.add_argument("--json", help="write the raw results here")
    a = p.parse_args(argv)
    res = bench_throughput(tuple(int(x) for x in a.workers.split(",")), size=a.size)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    sys.stdout.write(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
