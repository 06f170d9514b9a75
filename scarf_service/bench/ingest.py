"""The upload path alone, in process (no HTTP): ``threads`` robots, each its own session, uploading back to back
into ONE map through ``MapService.add_keyframe`` (issue 15; decision record docs/decisions/0002-upload-path.md).

Reports uploads/s, per-upload latency and the process's CPU per upload, first into an empty map and then into
the same map after ``grow`` more uploads (the map state grows with the map); with ``--state 300,1800`` what the
map state alone costs one upload group at those sizes (``bench_state``). Uses only the service API that
every version has, so that another checkout can be measured the same way:
``PYTHONPATH=<checkout> .venv/bin/python scarf_service/bench/ingest.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def _round(threads: int, per_thread: int, svc: object, map_id: str, metas: list, images: list[bytes],
           start: int) -> dict:
    lat: list[float] = []
    guard = threading.Lock()

    def robot(r: int) -> None:
        for i in range(per_thread):
            k = start + i
            t = time.perf_counter()
            svc.add_keyframe("default", map_id, f"r{r:02d}-{k:06d}", metas[r][k], images[(r + k) % len(images)])  # type: ignore[attr-defined]
            with guard:
                lat.append(time.perf_counter() - t)

    c0, w0 = os.times(), time.perf_counter()
    ts = [threading.Thread(target=robot, args=(r,)) for r in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    c1, wall = os.times(), time.perf_counter() - w0
    a = np.asarray(lat) * 1e3
    n = threads * per_thread
    return {"uploads": n, "per_s": round(n / wall, 1), "p50_ms": round(float(np.percentile(a, 50)), 1),
            "p99_ms": round(float(np.percentile(a, 99)), 1),
            "cpu_ms_per_upload": round((c1.user + c1.system - c0.user - c0.system) / n * 1e3, 2)}


def bench_ingest(threads: int = 50, per_thread: int = 10, grow: int = 30) -> dict:
    """An empty map, then the same map after ``grow`` more uploads per robot."""
    from scarf_service.bench.service import MAP_CONFIG, _images, _meta
    from scarf_service.compose import build_service
    from scarf_service.config import load_settings
    from scarf_service.schemas import KeyframeMeta

    images = _images(8)
    total = 2 * per_thread + grow
    metas = [[KeyframeMeta.model_validate({**json.loads(_meta(k, r)), "session": f"robot-{r:02d}"})
              for k in range(total)] for r in range(threads)]
    with tempfile.TemporaryDirectory(prefix="scarf-bench-ingest-") as tmp:
        svc = build_service(load_settings(data_dir=Path(tmp), redis_url=None, api_keys=None, api_keys_file=None,
                                          embedded_workers=0, max_queue_depth=1_000_000_000))
        m = svc.create_map("default", "ingest", MAP_CONFIG).map_id
        res = {"threads": threads, "loadavg_1m": round(os.getloadavg()[0], 2),
               "empty_map": _round(threads, per_thread, svc, m, metas, images, 0)}
        _round(threads, grow, svc, m, metas, images, per_thread)
        folder = Path(tmp, "tenants/default/maps", m)
        st = (folder / "state.json").stat().st_size
        segs = folder / "state-submaps"  # sealed segments (docs/decisions/0003-state-segments.md; absent before)
        seg_bytes = sum(f.stat().st_size for f in segs.iterdir()) if segs.is_dir() else 0
        res["grown_map"] = {**_round(threads, per_thread, svc, m, metas, images, per_thread + grow),
                            "state_json_bytes": st, "segment_bytes": seg_bytes}
        svc.queue.stop()
    return res


def _grown_state(submaps: int, sessions: int = 50) -> Any:
    """A map state as ``sessions`` robots leave it after ``submaps`` submaps of 6 keyframes (pending)."""
    from scarf_service.storage.records import MapState, SessionState, SubmapRecord

    st = MapState(keyframes_received=5 * submaps, keyframes_selected=5 * submaps, next_submap=submaps)
    for s in range(sessions):
        st.sessions[f"robot-{s:02d}"] = SessionState(selector={"last_pose": [0.0] * 16, "spacings": [0.05] * 10},
                                                    batcher={"pending": ["a", "b"]})
    for i in range(submaps):
        sid, session = f"sm-{i:06d}", f"robot-{i % sessions:02d}"
        st.submaps[sid] = SubmapRecord(submap_id=sid, session=session, keyframe_ids=[f"r-{i}-{k}" for k in range(6)],
                                       anchor_keyframe_id=f"r-{i}-3", d_max=4.2, queued_at=time.time())
        st.submap_order.append(sid)
        st.sessions[session].submap_ids.append(sid)
    return st


def bench_state(submaps: list[int], repeats: int = 15) -> list[dict]:
    """What the map state costs one upload group as the map grows: CPU (user + system, median of ``repeats``) of
    the group's state write (``get_state_for_update`` + ``commit_keyframes``, durable) and of the other API
    process's read after it (``get_state_for_update`` in a second repository), and state.json's size."""
    from scarf_service.storage.local import LocalStorage
    from scarf_service.storage.repository import MapRepository

    def cpu_ms(fn: Any) -> float:
        out = []
        for _ in range(repeats):
            t = time.process_time()
            fn()
            out.append(time.process_time() - t)
        return float(np.median(out)) * 1e3

    def one_size(n: int, tmp: str) -> dict:
        one, other = MapRepository(LocalStorage(tmp)), MapRepository(LocalStorage(tmp))
        one.put_state("t", "m", _grown_state(n))
        other.get_state_for_update("t", "m")

        def group() -> None:
            st = one.get_state_for_update("t", "m")
            st.keyframes_received += 1
            one.commit_keyframes("t", "m", [], [], st)

        def group_then_other() -> None:
            group()
            other.get_state_for_update("t", "m")

        write = cpu_ms(group)
        read = cpu_ms(group_then_other) - write
        return {"submaps": n, "state_json_bytes": Path(tmp, "tenants/t/maps/m/state.json").stat().st_size,
                "group_write_cpu_ms": round(write, 2), "other_process_read_cpu_ms": round(read, 2)}

    rows = []
    for n in submaps:
        with tempfile.TemporaryDirectory(prefix="scarf-bench-state-") as tmp:
            rows.append(one_size(n, tmp))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=50)
    ap.add_argument("--per-thread", type=int, default=10)
    ap.add_argument("--grow", type=int, default=30)
    ap.add_argument("--state", help="instead: the map state's cost per upload group at these submap counts "
                                    "(comma-separated, e.g. 300,1800)")
    args = ap.parse_args(argv)
    if args.state:
        print(json.dumps(bench_state([int(x) for x in args.state.split(",")])))
        return 0
    print(json.dumps(bench_ingest(args.threads, args.per_thread, args.grow)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
