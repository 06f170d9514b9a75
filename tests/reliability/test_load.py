"""Load: 50 robots, each its own SLAM session, upload posed keyframes at 3 Hz to ONE map of a real
`scarf serve` (embedded mode, processing running), then the map drains. The only error allowed is the
documented back-pressure (503 with Retry-After, after which the robot sends the same keyframe again); every
acknowledged keyframe is stored, every submap ends `done`, and the server's memory (RSS) and open files stay
flat (sampled every 5 s with psutil).

The suite runs ``SCARF_LOAD_SECONDS`` seconds of uploads (default 12); the full run of docs/reliability.md::

    SCARF_LOAD_SECONDS=60 .venv/bin/python -m pytest tests/reliability/test_load.py -s
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import psutil
import pytest

from scarf_service.client import keyframe_parts
from scarf_service.datasets.loader import load_dataset
from tests.reliability.conftest import start_scarf_serve, stop
from tests.reliability.support import PROBLEM, wait_complete

pytestmark = [pytest.mark.load, pytest.mark.slow]  # a server under 12 s of load

ROBOTS = int(os.environ.get("SCARF_LOAD_ROBOTS", "50"))
RATE_HZ = float(os.environ.get("SCARF_LOAD_RATE_HZ", "3"))
SECONDS = float(os.environ.get("SCARF_LOAD_SECONDS", "12"))
FLUSH = SECONDS >= 30  # the full run also flushes before draining
SAMPLE_S = 5.0
N_POSES = 30  # the robots go back and forth along the first N_POSES poses of the synthetic room


@dataclass
class Sample:
    t: float
    rss_mb: float
    fds: int
    phase: str


@dataclass
class Robot:
    index: int
    acked: list[str] = field(default_factory=list)
    answers: Counter[int] = field(default_factory=Counter)
    errors: list[str] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)


def test_fifty_robots_on_one_map(tmp_path: Path) -> None:
    srv, proc = start_scarf_serve(tmp_path / "data", tmp_path / "serve.log", embedded_workers="1",
                                  max_queue_depth="8", log_level="WARNING")
    server = psutil.Process(proc.pid)
    samples: list[Sample] = []
    phase = ["idle"]
    stop_sampling = threading.Event()

    def sampler() -> None:
        t0 = time.monotonic()
        while True:
            samples.append(Sample(round(time.monotonic() - t0, 1), server.memory_info().rss / 2**20, server.num_fds(),
                                  phase[0]))
            if stop_sampling.wait(SAMPLE_S):
                return

    try:
        ds = load_dataset(f"synthetic:room?frames={N_POSES}&seed=1")
        frames = [ds.frame(i) for i in range(N_POSES)]
        parts = [keyframe_parts(f) for f in frames]  # encoded once: the robots only send
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            r = c.post("/v1/maps", json={"name": "load", "config": {"processing_resolution": 252,
                                                                     "keyframe_selection": "all", "batch_size": 4}})
            map_id = r.json()["map_id"]
        th_s = threading.Thread(target=sampler, daemon=True)
        th_s.start()
        time.sleep(0.2)
        phase[0] = "upload"
        t_start = time.monotonic()
        t_stop = t_start + SECONDS
        robots = [Robot(i) for i in range(ROBOTS)]

        def run(robot: Robot) -> None:
            session = f"robot-{robot.index:02d}"
            k = 0
            with httpx.Client(base_url=srv.url, timeout=60) as cl:
                next_at = t_start + robot.index / (ROBOTS * RATE_HZ)  # spread over the first period
                while True:
                    now = time.monotonic()
                    if now >= t_stop:
                        return
                    if now < next_at:
                        time.sleep(next_at - now)
                    i = k % (2 * N_POSES - 2)
                    i = i if i < N_POSES else 2 * N_POSES - 2 - i
                    kf = f"{session}-{k:05d}"
                    p = dict(parts[i])
                    meta = p["meta"][1].decode().replace(f'"session": "{frames[i].session}"', f'"session": "{session}"')
                    meta = meta.replace(f'"timestamp": {frames[i].timestamp}', f'"timestamp": {1.0 + k / RATE_HZ}')
                    p["meta"] = ("meta.json", meta.encode(), "application/json")
                    t0 = time.monotonic()
                    try:
                        resp = cl.put(f"/v1/maps/{map_id}/keyframes/{kf}", files=p)
                    except httpx.HTTPError as e:
                        robot.errors.append(f"{kf}: {type(e).__name__}: {e}")
                        return
                    robot.latencies.append(time.monotonic() - t0)
                    robot.answers[resp.status_code] += 1
                    if resp.status_code in (200, 201):
                        robot.acked.append(kf)
                        k += 1
                        next_at += 1.0 / RATE_HZ
                    elif resp.status_code == 503 and resp.headers.get("retry-after") and \
                            resp.headers["content-type"].startswith(PROBLEM):
                        next_at = time.monotonic() + float(resp.headers["retry-after"])  # the same keyframe again
                    else:
                        robot.errors.append(f"{kf}: {resp.status_code} {resp.text[:200]}")
                        return

        ths = [threading.Thread(target=run, args=(r,)) for r in robots]
        for t in ths:
            t.start()
        for t in ths:
            t.join(SECONDS + 120)
        upload_s = time.monotonic() - t_start
        phase[0] = "drain"
        acked = [kf for r in robots for kf in r.acked]
        if FLUSH:  # each session's partial batch becomes a submap too (50 more submaps to drain)
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                assert c.post(f"/v1/maps/{map_id}/flush").status_code == 202
        from scarf_service.client import ScarfClient

        client = ScarfClient(srv.url, timeout=60)
        t_drain = time.monotonic()
        st = wait_complete(client, map_id, len(acked), timeout=300 + 10 * SECONDS)
        drain_s = time.monotonic() - t_drain
        phase[0] = "drained"
        time.sleep(SAMPLE_S + 0.5)
        stop_sampling.set()
        th_s.join(10)

        answers = sum((r.answers for r in robots), Counter())
        lat = sorted(x for r in robots for x in r.latencies)
        print(f"\nload: {ROBOTS} robots x {RATE_HZ:g} Hz for {SECONDS:g} s (uploads took {upload_s:.1f} s): "
              f"{len(acked)} keyframes acknowledged ({len(acked) / upload_s:.1f}/s), answers {dict(answers)}, "
              f"latency p50 {lat[len(lat) // 2] * 1e3:.0f} ms p99 {lat[int(len(lat) * 0.99)] * 1e3:.0f} ms; "
              f"drained in {drain_s:.1f} s: {st['submaps']}")
        print("samples (t s, RSS MiB, open files, phase): " +
              ", ".join(f"({s.t:g}, {s.rss_mb:.0f}, {s.fds}, {s.phase})" for s in samples))
        assert not [e for r in robots for e in r.errors], [e for r in robots for e in r.errors][:10]
        assert set(answers) <= {201, 503}, answers
        assert st["submaps"]["failed"] == 0 and st["submaps"]["done"] == st["submaps"]["total"] > 0, st
        assert st["keyframes"]["received"] == len(acked) == len(set(acked))
        listed = {p["keyframe_id"] for p in client.http.get(f"/v1/maps/{map_id}/trajectory").json()["poses"]}
        assert listed == set(acked)
        client.close()
        # flat: memory levels off while the robots upload. The caches fill (the loaded-submap cache is bounded at
        # 64 MiB, jobs/reads.py), so the typical (median) RSS of the second half of the upload phase stays within
        # 25 % + 64 MiB of the first sample (5 s in: the models and buffers are in by then), and no sample of it
        # reaches 2x. (The drain's whole-map jobs and the fused-map assembly hold every submap of the map for a
        # moment: memory in proportion to the map, not to time; docs/reliability.md gives their peaks.) Open files
        # stay within the robots' connections and, drained, come back to within 8 of the idle server's
        idle, upload = samples[0], [s for s in samples if s.phase == "upload"]
        assert len(upload) >= 2, samples
        late = sorted(s.rss_mb for s in upload[len(upload) // 2:])
        assert late[len(late) // 2] < 1.25 * upload[0].rss_mb + 64, samples
        assert max(s.rss_mb for s in upload) < 2 * upload[0].rss_mb, samples
        assert max(s.fds for s in samples) < idle.fds + ROBOTS + 32, samples
        assert samples[-1].fds <= idle.fds + 8, samples
    finally:
        stop(proc)
