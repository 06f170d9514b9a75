"""Support for the distributed-mode tests (no tests here): a private Redis server with append-only
persistence, real `scarf serve` and `scarf worker` processes on loopback, a shared data directory."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
import redis

from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[2]
SCARF = ROOT / ".venv" / "bin" / "scarf"
SMALL = {"processing_resolution": 252, "keyframe_selection": "all", "batch_size": 4}
SOURCE = "synthetic:room?frames=30&seed=1"


def scarf_cmd() -> list[str]:
    return [str(SCARF)] if SCARF.exists() else [sys.executable, "-m", "scarf_service.cli"]


def wait_healthy(url: str, alive: Callable[[], bool], failure: Callable[[], str], timeout: float = 60.0) -> None:
    """Poll ``url``/healthz until it answers 200; RuntimeError(``failure()``) when the process dies first
    (``alive()`` false) or ``timeout`` seconds pass."""
    t_end = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if not alive() or time.monotonic() > t_end:
            raise RuntimeError(failure())
        time.sleep(0.1)


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def alive(self) -> bool:
        return self.popen.poll() is None


@dataclass
class Cluster:
    """A Redis server, API and worker processes sharing ``data_dir``. Everything it starts, it stops."""

    tmp: Path
    visibility_timeout_s: float = 4.0
    retries: int = 2
    redis_port: int = 0
    extra_env: dict[str, str] = field(default_factory=dict)  # more settings of every process it starts
    procs: list[Proc] = field(default_factory=list)
    _redis_pid: int | None = None

    def __post_init__(self) -> None:
        if shutil.which("redis-server") is None:
            pytest.skip("redis-server is not installed")
        self.data_dir = self.tmp / "data"
        self.redis_dir = self.tmp / "redis"
        self.redis_dir.mkdir(parents=True, exist_ok=True)
        self.redis_port = free_port()
        self.start_redis()

    # -- redis ----------------------------------------------------------------------------------------
    @property
    def redis_url(self) -> str:
        return f"redis://127.0.0.1:{self.redis_port}/0"

    def redis(self) -> redis.Redis:
        return redis.Redis.from_url(self.redis_url)

    def start_redis(self) -> None:
        pidfile = self.redis_dir / "redis.pid"
        subprocess.run(["redis-server", "--bind", "127.0.0.1", "--port", str(self.redis_port), "--dir",
                        str(self.redis_dir), "--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
                        "--daemonize", "yes", "--pidfile", str(pidfile),
                        "--logfile", str(self.redis_dir / "redis.log")], check=True)
        t_end = time.monotonic() + 10
        while True:
            try:
                if self.redis().ping():
                    break
            except redis.RedisError:
                pass
            if time.monotonic() > t_end:
                raise RuntimeError("redis-server did not start")
            time.sleep(0.05)
        self._redis_pid = int(pidfile.read_text().strip())

    def stop_redis(self) -> None:
        """Graceful shutdown (SIGTERM: the append-only file is flushed), waiting until the process is gone."""
        if self._redis_pid is None:
            return
        os.kill(self._redis_pid, signal.SIGTERM)
        t_end = time.monotonic() + 15
        while time.monotonic() < t_end:
            try:
                os.kill(self._redis_pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        self._redis_pid = None

    # -- processes ------------------------------------------------------------------------------------
    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SCARF_")}
        env.update({"SCARF_REDIS_URL": self.redis_url, "SCARF_DATA_DIR": str(self.data_dir),
                    "SCARF_VISIBILITY_TIMEOUT_S": str(self.visibility_timeout_s),
                    "SCARF_JOB_RETRIES": str(self.retries), "SCARF_LOG_LEVEL": "INFO",
                    "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
        env.update(self.extra_env)
        env.update(extra)
        return env

    def _spawn(self, name: str, args: list[str], env: dict[str, str]) -> Proc:
        log = self.tmp / f"{name}-{len(self.procs)}.log"
        f = open(log, "wb")  # noqa: SIM115 - the process owns it
        p = subprocess.Popen([*scarf_cmd(), *args], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
        f.close()
        proc = Proc(name, p, log)
        self.procs.append(proc)
        return proc

    def start_api(self, port: int | None = None, embedded: bool = False, wait: bool = True) -> tuple[Proc, str]:
        port = port or free_port()
        env = self.env()
        if embedded:
            env.pop("SCARF_REDIS_URL")
        proc = self._spawn("api", ["serve", "--host", "127.0.0.1", "--port", str(port)], env)
        url = f"http://127.0.0.1:{port}"
        if wait:
            wait_healthy(url, proc.alive, lambda: f"API did not start:\n{proc.text()[-3000:]}")
        return proc, url

    def start_worker(self, kinds: str | None = None, wait: bool = True) -> Proc:
        args = ["worker"] + (["--kinds", kinds] if kinds else [])
        proc = self._spawn("worker", args, self.env())
        if wait:
            self.wait_log(proc, "scarf worker ready")
        return proc

    def wait_log(self, proc: Proc, text: str, timeout: float = 60) -> None:
        t_end = time.monotonic() + timeout
        while text not in proc.text():
            if not proc.alive() or time.monotonic() > t_end:
                raise RuntimeError(f"{proc.name} did not log {text!r}:\n{proc.text()[-3000:]}")
            time.sleep(0.1)

    def broker_id(self, worker: Proc) -> str:
        """The Dramatiq broker id of a started worker (its heartbeat and acknowledgement sets are keyed by it)."""
        m = re.search(r"worker consuming \S+ \(pid \d+, broker ([0-9a-f-]+)", worker.text())
        assert m, f"no broker id in the worker's log:\n{worker.text()[-3000:]}"
        return m.group(1)

    def kill(self, proc: Proc) -> None:
        """SIGKILL, then reap."""
        if proc.alive():
            proc.popen.send_signal(signal.SIGKILL)
        proc.popen.wait(10)

    def close(self) -> None:
        for p in self.procs:
            if p.alive():
                p.popen.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.popen.wait(15)
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait(5)
        self.stop_redis()

    # -- observing jobs -------------------------------------------------------------------------------
    def running(self, kind: str) -> dict[str, dict]:
        """job_id -> runner entry (pid, …) of jobs of ``kind`` marked running (live or dead workers)."""
        import json

        raw = self.redis().hgetall(f"scarf:run:{kind}")
        return {k.decode(): json.loads(v) for k, v in raw.items()}

    def order_log(self, tenant: str, map_id: str) -> list[tuple[str, int, str]]:
        raw = self.redis().lrange(f"scarf:order:{tenant}/{map_id}", 0, -1)
        out = []
        for r in raw:
            ev, seq, jid = r.decode().split(":")
            out.append((ev, int(seq), jid))
        return out


def assert_lane_order(log: list[tuple[str, int, str]], n_expected: int | None = None) -> None:
    """Map jobs of one map never overlap and run in sequence order: start/end alternate, and a job that
    started again (after a worker was killed mid-job) is the one that had not ended; seqs never go back."""
    assert log, "no map job ran"
    open_job: tuple[int, str] | None = None
    last_end = 0
    for ev, seq, jid in log:
        if ev == "start":
            if open_job is not None:  # the previous start never ended: only a redelivery of that same job
                assert (seq, jid) == open_job, f"map job {seq} started while {open_job[0]} was running: {log}"
            assert seq > last_end, f"map job {seq} started after {last_end} had finished: {log}"
            open_job = (seq, jid)
        else:
            assert open_job == (seq, jid), f"end of {seq} without its start: {log}"
            assert seq == last_end + 1, f"map jobs skipped from {last_end} to {seq}: {log}"
            last_end, open_job = seq, None
    assert open_job is None
    if n_expected is not None:
        assert last_end == n_expected
