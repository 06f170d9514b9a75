"""Fault injection in the distributed mode, with real processes: a private redis-server with append-only
persistence, a `scarf serve` and a `scarf worker` process on a shared data directory. Each trial maps a
short sequence and SIGKILLs a random process (the worker, the API, Redis, or two of them at once) at a
random moment of the run, then restarts what it killed. Every trial must end with no acknowledged keyframe
lost, every submap `done`, and the map equal within tolerance to an undisturbed run.

The suite runs ``SCARF_FAULT_TRIALS`` trials (default 5) with the seed ``SCARF_FAULT_SEED`` (default 14,
printed). The full run of docs/reliability.md::

    SCARF_FAULT_TRIALS=20 .venv/bin/python -m pytest tests/reliability/test_faults.py -s

writes one JSON line per trial to ``SCARF_FAULT_REPORT`` when that is set.
"""

from __future__ import annotations

import json
import os
import random
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx
import pytest

from scarf_service.client import ScarfClient
from scarf_service.datasets.loader import load_dataset
from tests.conftest import free_port
from tests.reliability.support import RunResult, collect, compare_runs, retrying, upload_retrying, wait_complete
from tests.service.test_distributed_support import SMALL, Cluster, Proc, assert_lane_order

pytestmark = [pytest.mark.redis, pytest.mark.faults, pytest.mark.slow]  # processes killed and restarted

N_FRAMES = 10
SOURCE = f"synthetic:room?frames={N_FRAMES}&seed=1"
# what one trial kills: each single process, and each pair
TARGETS: list[tuple[str, ...]] = [("worker",), ("api",), ("redis",), ("worker", "api"), ("api", "redis"),
                                  ("worker", "redis")]


def trials_from_env() -> tuple[int, int]:
    return int(os.environ.get("SCARF_FAULT_TRIALS", "5")), int(os.environ.get("SCARF_FAULT_SEED", "14"))


@dataclass
class Trial:
    index: int
    targets: tuple[str, ...]
    kill_at_s: float  # after the map was created
    phase: str = ""  # what the run was doing when the kill came: uploading / processing
    acknowledged: int = 0
    lost: list[str] = field(default_factory=list)
    restart_s: dict[str, float] = field(default_factory=dict)  # restart -> ready, per process
    run_s: float = 0.0  # map created -> every submap done
    delay_s: float = 0.0  # run_s minus the undisturbed run's
    diffs: list[str] = field(default_factory=list)
    error: str | None = None


class FaultCluster(Cluster):
    """The Cluster of the distributed tests, with the API on a fixed port and SIGKILL for every process."""

    api_port: int = 0
    api: Proc | None = None
    worker: Proc | None = None

    def boot(self) -> str:
        self.api_port = free_port()
        self.api, url = self.start_api(port=self.api_port)
        self.worker = self.start_worker()
        return url

    def sigkill(self, target: str) -> None:
        if target == "redis":
            assert self._redis_pid is not None
            os.kill(self._redis_pid, signal.SIGKILL)
            t_end = time.monotonic() + 10
            while time.monotonic() < t_end:
                try:
                    os.kill(self._redis_pid, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.01)
            self._redis_pid = None
        else:
            proc = self.api if target == "api" else self.worker
            assert proc is not None and proc.alive(), f"{target} was not running"
            self.kill(proc)

    def restart(self, target: str) -> float:
        """Start ``target`` again; the seconds until it is ready (Redis answers, the API's /healthz, the
        worker's log line)."""
        t0 = time.monotonic()
        if target == "redis":
            self.start_redis()  # same port and directory: the append-only file is replayed
        elif target == "api":
            self.api, _ = self.start_api(port=self.api_port)
        else:
            self.worker = self.start_worker()
        return time.monotonic() - t0


def _run(client: ScarfClient, ds: object, name: str, on_start: object = None) -> tuple[str, list[str], float]:
    """Map the sequence: upload every frame (retrying through failures), flush, wait until complete.
    Returns the map id, the ids of the acknowledged keyframes and the seconds it took."""
    t0 = time.monotonic()
    map_id = retrying(client.create_map, name, SMALL)["map_id"]
    acked: list[str] = []
    done = threading.Event()
    errors: list[BaseException] = []

    def uploader() -> None:
        try:
            for i in range(N_FRAMES):
                frame = ds.frame(i)  # type: ignore[attr-defined]
                upload_retrying(client, map_id, frame)
                acked.append(frame.keyframe_id)
            retrying(client.flush, map_id)
        except BaseException as e:  # reported by the main thread
            errors.append(e)
        finally:
            done.set()

    th = threading.Thread(target=uploader, name="uploader")
    th.start()
    if on_start is not None:
        on_start(t0, acked, done)  # type: ignore[operator]
    th.join(300)
    assert not th.is_alive(), "uploads did not finish"
    if errors:
        raise errors[0]
    retrying(client.flush, map_id)  # a flush answered just before a crash may not have been stored: again
    wait_complete(client, map_id, N_FRAMES, timeout=240)
    return map_id, acked, time.monotonic() - t0


def test_sigkill_trials(tmp_path: Path) -> None:
    n_trials, seed = trials_from_env()
    print(f"\nfault injection: {n_trials} trials, seed {seed} (SCARF_FAULT_SEED={seed} repeats them)")
    rng = random.Random(seed)
    c = FaultCluster(tmp_path, visibility_timeout_s=3.0, retries=3)
    report_path = os.environ.get("SCARF_FAULT_REPORT")
    try:
        url = c.boot()
        client = ScarfClient(url, timeout=30)
        ds = load_dataset(SOURCE)
        world = ds.world  # type: ignore[attr-defined]
        ref_id, _, ref_s = _run(client, ds, "undisturbed")
        ref: RunResult = collect(client, ref_id, tmp_path, client.map_status(ref_id), ref_s)
        assert ref.status["submaps"]["done"] == ref.status["submaps"]["total"] >= 3
        assert ref.status["submaps"]["failed"] == 0 and len(ref.points) > 1000
        print(f"undisturbed run: {ref_s:.1f} s, {ref.status['submaps']['total']} submaps, {len(ref.points)} points")
        # every kind of target at least once in the first len(TARGETS) trials, then random ones
        order = rng.sample(TARGETS, len(TARGETS))
        plan = [order[i] if i < len(order) else rng.choice(TARGETS) for i in range(n_trials)]
        trials: list[Trial] = []
        for i, targets in enumerate(plan):
            trial = Trial(i, targets, round(rng.uniform(0.05, 0.95) * ref_s, 2))

            def inject(t0: float, acked: list[str], done: threading.Event, trial: Trial = trial) -> None:
                while time.monotonic() < t0 + trial.kill_at_s:
                    time.sleep(0.01)
                trial.phase = "processing" if done.is_set() else f"uploading ({len(acked)} acknowledged)"
                for t in trial.targets:
                    c.sigkill(t)
                for t in sorted(trial.targets, key=lambda t: t != "redis"):  # Redis first: the others need it
                    trial.restart_s[t] = round(c.restart(t), 2)

            try:
                map_id, acked, run_s = _run(client, ds, f"trial-{i}", inject)
                trial.acknowledged, trial.run_s = len(acked), round(run_s, 2)
                trial.delay_s = round(run_s - ref_s, 2)
                trial.lost = [kf for kf in acked
                              if retrying(client.http.get, f"/v1/maps/{map_id}/keyframes/{kf}").status_code != 200]
                run = collect(client, map_id, tmp_path, client.map_status(map_id), run_s)
                if run.status["submaps"]["failed"] or run.status["submaps"]["done"] != run.status["submaps"]["total"]:
                    trial.diffs.append(f"submaps {run.status['submaps']}, last error {run.status['last_error']}")
                trial.diffs += compare_runs(run, ref, world)
                if run.trajectory != ref.trajectory:
                    trial.diffs.append("trajectory differs from the undisturbed run's")
                assert_lane_order(c.order_log("default", map_id))
            except (AssertionError, TimeoutError, httpx.HTTPError, RuntimeError) as e:
                trial.error = f"{type(e).__name__}: {e}"[:2000]
            trials.append(trial)
            ok = trial.error is None and not trial.lost and not trial.diffs
            print(f"trial {i:2d} kill {'+'.join(targets):13s} at {trial.kill_at_s:5.1f} s ({trial.phase}): "
                  f"{'survived' if ok else 'FAILED'}; restart {trial.restart_s}, run {trial.run_s:.1f} s "
                  f"(+{trial.delay_s:.1f} s), lost {len(trial.lost)}"
                  + ("" if ok else f"; {trial.error or ''} {trial.diffs}"))
            if report_path:
                with open(report_path, "a") as f:
                    f.write(json.dumps({"seed": seed, "ref_s": round(ref_s, 2), **asdict(trial)}) + "\n")
            if trial.error and not all(p.alive() for p in (c.api, c.worker) if p is not None):
                break  # the cluster itself is broken: the remaining trials would say nothing new
        survived = [t for t in trials if t.error is None and not t.lost and not t.diffs]
        print(f"fault injection: {len(survived)}/{n_trials} trials survived, "
              f"{sum(len(t.lost) for t in trials)} acknowledged keyframes lost")
        assert len(survived) == n_trials, [asdict(t) for t in trials if t not in survived]
        client.close()
    finally:
        c.close()
