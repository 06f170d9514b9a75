"""``scarf bench runtime``: engine stages per submap (issue 3), depth and matching backends (issue 4), map-level
figures (issue 5) and the paper's per-submap runtime table from real runs.

Parts (each a function returning a JSON-ready dict; ``bench_runtime`` runs them all):

- ``stage_benches``: frame-scale optimization, confidence filter + back-projection, fusion, matching of one
  6-frame 504x378 submap (the stage benchmarks of ``bench.stages``, ``bench.fusion_bench``,
  ``bench.matching_bench``) on **one core**: they run in a child process with ``OMP_NUM_THREADS=1`` (and
  torch / OpenCV set to one thread by the benchmarks themselves).
- ``depth_benches``: seconds per 6-frame batch of each depth backend (``bench.depth_bench``), all cores.
- ``map_benches``: submap-scale windows and the 500-submap global solve, 10 M point assembly, PLY bytes per
  point (``bench.global_bench``).
- ``real_run_breakdown``: a 7-Scenes sequence mapped through the service's job code at 504 (uploaded Kinect
  depth, and MVS): mean seconds per submap of each stage, as the paper's runtime table.
- ``server_memory``: peak RSS of a ``scarf serve`` process that assembles and serves a map of N points
  (submaps of real size written straight into its data directory, then ``GET map.ply`` twice).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.bench.server import free_port, start_server, stop_server

SIZES: dict[str, dict[str, Any]] = {
    "small": {"repeats": 2, "depth_backends": ("uploaded",), "depth_repeats": {252: 1},
              "assembly_points": 200_000, "submap_opt_repeats": 1, "real_frames": 11, "real_resolution": 252,
              "real_mvs": False, "server_points": 200_000},
    # MVS costs tens of seconds per 504x378 batch on this CPU: one repeat there, and no MVS real run
    "default": {"repeats": 15, "depth_backends": ("uploaded", "mvs", "da3-small"), "depth_repeats": {252: 2, 504: 1},
                "assembly_points": 10_000_000, "submap_opt_repeats": 5, "real_frames": 31, "real_resolution": 504,
                "real_mvs": False, "server_points": 10_000_000},
}
ONE_CORE_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: glibc's allocator as every ``scarf`` command sets it (``scarf_service.process.tune_allocator``: 2 arenas,
#: glibc's sliding mmap threshold), through glibc's environment variables: a child process measures what a
#: worker does
SCARF_ALLOCATOR_ENV = {"MALLOC_ARENA_MAX": "2"}
#: Points per submap of the server-memory map: a fused 6-frame 504x378 submap (bench.fusion_bench: ~370 k).
SERVER_POINTS_PER_SUBMAP = 370_000


def _log(msg: str) -> None:
    print(f"[bench runtime {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _seven_scenes() -> Path | None:
    from scarf_service.bench.quality import SEVEN_SCENES_DIR

    return SEVEN_SCENES_DIR if (SEVEN_SCENES_DIR / "camera-intrinsics.txt").exists() else None


# -- issue 3: stages on one core ------------------------------------------------------------------------------
def _stage_benches_here(repeats: int) -> dict:
    from scarf_service.bench.fusion_bench import bench_fusion
    from scarf_service.bench.matching_bench import bench_matching
    from scarf_service.bench.stages import bench_filter_backproject, bench_frame_scale

    out: dict = {"omp_num_threads": os.environ.get("OMP_NUM_THREADS")}
    out["frame_scale"] = bench_frame_scale(repeats)
    out["filter_backproject"] = bench_filter_backproject(repeats)
    out["fusion"] = bench_fusion(max(3, repeats // 2))
    out["matching_analytic"] = bench_matching(max(2, repeats // 5))
    ss = _seven_scenes()
    if ss is not None:
        out["matching_7scenes"] = bench_matching(max(2, repeats // 5), data_dir=ss)
    return out


def stage_benches(repeats: int) -> dict:
    """The issue-3 stage benchmarks in a one-core child process (see the module docstring)."""
    if os.environ.get("OMP_NUM_THREADS") == "1":
        return _stage_benches_here(repeats)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "stages.json"
        subprocess.run([sys.executable, "-m", "scarf_service.bench.runtime", "--stages-only", str(path),
                        "--repeats", str(repeats)], env={**os.environ, **ONE_CORE_ENV}, check=True)
        return json.loads(path.read_text())


# -- issue 4: depth backends ----------------------------------------------------------------------------------
def depth_benches(backends: tuple[str, ...], repeats: dict[int, int]) -> list[dict]:
    """Seconds per 6-frame batch of every backend at every processing resolution (``repeats``: resolution ->
    repeats; this process's threads)."""
    from scarf_service.bench.depth_bench import bench_depth

    rows = []
    for res, n in repeats.items():
        for b in backends:
            try:
                rows.append(bench_depth(b, n, res))
            except Exception as e:  # a missing optional backend is a row that says so, not a crash
                rows.append({"backend": b, "resolution": res, "error": f"{type(e).__name__}: {e}"})
            _log(f"depth {b} @ {res}: {rows[-1].get('median_s', rows[-1].get('error'))}")
    return rows


# -- issue 5: map level ----------------------------------------------------------------------------------------
def map_benches(assembly_points: int, repeats: int) -> dict:
    """Submap-scale optimization windows, global map assembly of ``assembly_points``, PLY bytes per point."""
    from scarf_service.bench.global_bench import bench_assembly, bench_ply_bytes_per_point, bench_submap_opt

    out = {"submap_opt": bench_submap_opt(repeats)}
    _log(f"submap opt: {out['submap_opt']}")
    out["assembly"] = bench_assembly(assembly_points, n_submaps=max(10, assembly_points // 50_000), repeats=2)
    _log(f"assembly: {out['assembly']}")
    out["ply"] = bench_ply_bytes_per_point()
    return out


# -- the paper's runtime table from real runs -----------------------------------------------------------------
def real_run_breakdown(frames: int, resolution: int, with_mvs: bool, workers: int | None = None) -> dict:
    """Map the first ``frames`` of 7-Scenes (every 6th frame of the 10 Hz subset, 0.6 s apart; every frame a
    keyframe, batch 6) at ``resolution`` through the service's job code with uploaded Kinect depth and, with
    ``with_mvs``, with MVS depth: mean seconds per submap of each stage (wall clock, this shared machine; and the
    building thread's CPU seconds), and the feature extractions per submap. ``workers``: embedded worker threads
    (None: the settings' default)."""
    import dataclasses

    from scarf_service.bench.quality import map_frames
    from scarf_service.datasets.loader import load_dataset

    ss = _seven_scenes()
    if ss is None:  # no 7-Scenes here: the synthetic room at the same image size
        ds = load_dataset(f"synthetic:room?frames={4 * frames}&seed=0&width=640&height=480&depth=gt")
        source = "synthetic:room 640x480"
    else:
        ds = load_dataset(f"{ss}?stride=6")
        source = "7-Scenes redkitchen, stride 6"
    fr = [ds.frame(i) for i in range(min(frames, len(ds)))]
    out: dict = {"source": source, "frames": len(fr), "resolution": resolution}
    cfg = {"batch_size": 6, "keyframe_selection": "all", "processing_resolution": resolution}
    with tempfile.TemporaryDirectory() as d:
        run = map_frames(fr, Path(d) / "uploaded", {**cfg, "depth_source": "uploaded"}, name="runtime uploaded",
                         workers=workers)
        out["uploaded"] = {"submaps": len(run.submaps), "stage_seconds": run.stage_seconds(),
                           "stage_cpu_seconds": run.stage_cpu_seconds(), "wall_s": run.seconds,
                           "features": run.feature_use()}
        _log(f"real run uploaded: {out['uploaded']}")
        if with_mvs:
            nd = [dataclasses.replace(f, depth=None) for f in fr]
            run = map_frames(nd, Path(d) / "mvs", {**cfg, "depth_source": "mvs"}, name="runtime mvs", workers=workers)
            out["mvs"] = {"submaps": len(run.submaps), "stage_seconds": run.stage_seconds(), "wall_s": run.seconds}
            _log(f"real run mvs: {out['mvs']}")
    return out


# -- issue 12: the cost of one submap on one core ------------------------------------------------------------
#: the stages of a submap that are not depth inference (their sum is the issue-12 cost target, <= 0.45 s)
NON_DEPTH_STAGES = ("prepare", "filter", "matching", "frame_opt", "depth_correction", "frame_resolve", "denoise",
                    "fusion")


def cpu_ms(fn: Any, repeats: int) -> dict[str, float]:
    """Thread-CPU milliseconds of ``fn()`` (median and min over ``repeats`` calls after one warm-up call)."""
    fn()
    ts = []
    for _ in range(repeats):
        c0 = time.thread_time()
        fn()
        ts.append(time.thread_time() - c0)
    return {"cpu_median_ms": 1e3 * float(np.median(ts)), "cpu_min_ms": 1e3 * float(np.min(ts)),
            "repeats": repeats}


def _submap_cost_here(frames: int, resolution: int) -> dict:
    """What ``submap_cost`` measures, in this process (one thread: see there)."""
    import cv2

    from scarf_service.bench.fusion_bench import make_submap
    from scarf_service.engine.consistency import dense_correspondences
    from scarf_service.engine.depth_correction import fit_depth_correction
    from scarf_service.engine.fusion import fuse_frames

    tuned = all(os.environ.get(k) == v for k, v in SCARF_ALLOCATOR_ENV.items())
    out: dict = {"allocator_tuned": tuned, "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                 "load_avg_start": os.getloadavg()}
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    out["real_run"] = real_run_breakdown(frames, resolution, with_mvs=False, workers=1)
    sub = make_submap()  # the fusion benchmark's 6-frame 504x378 submap (analytic room, exact poses)
    args = sub.arrays()
    n = len(sub.depth)
    pairs = [(i, j) for i in range(n) for j in range(max(0, i - 5), i)]

    out["fusion"] = cpu_ms(lambda: fuse_frames(*args), 9)
    out["dense_all_pairs"] = {"pairs": len(pairs), **cpu_ms(
        lambda: dense_correspondences(sub.depth, sub.valid, sub.K, sub.T_world_cam, pairs), 5)}
    out["depth_correction_tilt"] = cpu_ms(
        lambda: fit_depth_correction(sub.depth, sub.valid, sub.K, sub.T_world_cam, "tilt"), 3)
    out["load_avg_end"] = os.getloadavg()
    return out


def submap_cost(frames: int = 31, resolution: int = 504, scarf_allocator: bool = True) -> dict:
    """Issue 12's cost: the real-run breakdown (``real_run_breakdown``, uploaded depth, one embedded worker)
    with each stage's CPU seconds of the building thread (``time.thread_time``) per 6-frame submap and the
    feature extractions, plus fusion, the dense geometric correspondences of all 15 pairs and the tilt depth
    correction of one 6-frame 504x378 submap (CPU ms). Runs in a child process on one core
    (``ONE_CORE_ENV``, one OpenCV / torch thread) with the allocator every ``scarf`` command sets
    (``SCARF_ALLOCATOR_ENV``; ``scarf_allocator=False``: glibc's default)."""
    if os.environ.get("OMP_NUM_THREADS") == "1":
        return _submap_cost_here(frames, resolution)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cost.json"
        subprocess.run([sys.executable, "-m", "scarf_service.bench.runtime", "--cost-only", str(path),
                        "--frames", str(frames), "--resolution", str(resolution), "--quiet"],
                       env={**os.environ, **ONE_CORE_ENV, **(SCARF_ALLOCATOR_ENV if scarf_allocator else {}),
                            "NUMPY_MADVISE_HUGEPAGE": "0"}, check=True)
        return dict(json.loads(path.read_text()))


def cost_markdown(cost: dict) -> str:
    """The issue-12 cost table: per stage mean wall / thread-CPU seconds per submap, features extracted."""
    rr = cost["real_run"]
    up = rr["uploaded"]
    wall, cpu = up["stage_seconds"], up.get("stage_cpu_seconds", {})
    L = [f"**Cost per 6-frame submap, one thread** ({rr['source']}, {rr['frames']} frames, {up['submaps']} "
         f"submaps, processing resolution {rr['resolution']}, uploaded depth; allocator tuned: "
         f"{cost['allocator_tuned']})", "", "| stage | wall s | CPU s (thread) |", "|---|---|---|"]
    for k in (*NON_DEPTH_STAGES, "features", "dense_correspondences"):
        if k in wall or k in cpu:
            L.append(f"| {k} | {wall.get(k, 0.0):.3f} | {cpu.get(k, 0.0):.3f} |")
    tw = sum(wall.get(k, 0.0) for k in NON_DEPTH_STAGES)
    tc = sum(cpu.get(k, 0.0) for k in NON_DEPTH_STAGES)
    L.append(f"| non-depth total | {tw:.3f} | {tc:.3f} |")
    fe = up.get("features")
    if fe and (fe["extracted"] or fe["reused"]):
        L.append(f"\nFeature extractions per submap: {fe['extracted']:.2f} extracted, {fe['reused']:.2f} reused.")
    L.append(f"\nOne 6-frame 504x378 submap (CPU ms, median): fusion {cost['fusion']['cpu_median_ms']:.1f}, dense "
             f"correspondences of all {cost['dense_all_pairs']['pairs']} pairs "
             f"{cost['dense_all_pairs']['cpu_median_ms']:.1f}, depth correction (tilt) "
             f"{cost['depth_correction_tilt']['cpu_median_ms']:.1f}. Load average "
             f"{cost['load_avg_start'][0]:.1f} at the start, {cost['load_avg_end'][0]:.1f} at the end.")
    return "\n".join(L) + "\n"


# -- issue 5: server memory -----------------------------------------------------------------------------------
def _rss(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM (peak) of ``pid`` in MiB (Linux /proc)."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "VmHWM:")):
            k, v = line.split(":", 1)
            out[k.lower() + "_mib"] = int(v.split()[0]) / 1024
    return out


def _populate_submaps(data_dir: Path, map_id: str, n_points: int) -> int:
    """Write ``done`` submaps of ``SERVER_POINTS_PER_SUBMAP`` points (6 frames of 504x378 arrays each, as real
    submaps store) and their anchor keyframes into the data directory; returns the number of submaps."""
    from scarf_service.engine.types import Submap
    from scarf_service.geometry.se3 import pose_to_quat_t
    from scarf_service.jobs.submaps import put_submap
    from scarf_service.storage.local import LocalStorage
    from scarf_service.storage.records import CameraRecord, KeyframeRecord, SubmapRecord
    from scarf_service.storage.repository import MapRepository

    repo = MapRepository(LocalStorage(data_dir))
    rng = np.random.default_rng(0)
    n_sub = max(1, int(np.ceil(n_points / SERVER_POINTS_PER_SUBMAP)))
    cam = CameraRecord(model="pinhole", width=640, height=480, fx=525.0, fy=525.0, cx=319.5, cy=239.5)
    state = repo.get_state("default", map_id)
    h, w = 378, 504
    left = n_points
    for k in range(n_sub):
        sid, kf = f"sm-{k:05d}", f"kf-{k:05d}"
        n = min(SERVER_POINTS_PER_SUBMAP, left)
        left -= n
        T = np.eye(4)
        T[:3, 3] = [0.2 * k, 0.0, 0.0]
        q, t = pose_to_quat_t(T)
        repo.put_keyframe("default", map_id, KeyframeRecord(
            keyframe_id=kf, timestamp=float(k), camera=cam, position=t.tolist(), orientation_xyzw=q.tolist(),
            image_ext="jpg", content_hash=kf, received_at=time.time(), selected=True, reason="bench",
            submap_ids=[sid]))
        pts = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
        put_submap(repo, "default", map_id, Submap(
            submap_id=sid, keyframe_ids=[kf], anchor_keyframe_id=kf, T_world_anchor=T, points=pts,
            colors=rng.integers(0, 255, (n, 3), dtype=np.uint8), confidence=rng.uniform(0.5, 2, n).astype(np.float32),
            pixel_index=np.full((6, h, w), -1, np.int32), depth=np.zeros((6, h, w), np.float32),
            depth_confidence=np.zeros((6, h, w), np.float32), K=np.repeat(np.eye(3)[None], 6, 0),
            T_world_cam=np.repeat(T[None], 6, 0), frame_scales=np.ones(6), session="default"))
        state.submaps[sid] = SubmapRecord(submap_id=sid, session="default", keyframe_ids=[kf], anchor_keyframe_id=kf,
                                          state="done", point_count=n, version=1)
        state.submap_order.append(sid)
    state.map_version += 1
    repo.put_state("default", map_id, state)
    return n_sub


def server_memory(n_points: int) -> dict:
    """Peak RSS of ``scarf serve`` (embedded mode, no workers) while it assembles and serves an ``n_points``
    map: ``GET map.ply?voxel_size=0&confidence_percentile=0`` (every point) twice (assembled, then cached)."""
    import httpx

    with tempfile.TemporaryDirectory(prefix="scarf-bench-rss-") as d:
        data_dir, port = Path(d), free_port()
        proc = start_server(data_dir, port)
        url = f"http://127.0.0.1:{port}"
        try:
            idle = _rss(proc.pid)
            with httpx.Client(base_url=url, timeout=600) as c:
                m = c.post("/v1/maps", json={"name": "rss-bench"}).json()["map_id"]
                n_sub = _populate_submaps(data_dir, m, n_points)
                q = {"voxel_size": 0, "confidence_percentile": 0}
                times, sizes = [], []
                for _ in range(2):
                    t0 = time.perf_counter()
                    r = c.get(f"/v1/maps/{m}/map.ply", params=q)
                    times.append(time.perf_counter() - t0)
                    if r.status_code != 200:
                        raise RuntimeError(f"map.ply: HTTP {r.status_code} {r.text[:200]}")
                    sizes.append(len(r.content))
            after = _rss(proc.pid)
        finally:
            stop_server(proc)
    return {"points": n_points, "submaps": n_sub, "ply_bytes": sizes[0], "bytes_per_point": sizes[0] / n_points,
            "assemble_and_serve_s": times[0], "cached_serve_s": times[1], "idle": idle, "after": after,
            "peak_rss_mib": after["vmhwm_mib"]}


# -- all of it --------------------------------------------------------------------------------------------------
def bench_runtime(size: str = "default", out: Path | None = None) -> dict:
    """Every part of ``SIZES[size]``; writes ``runtime.json`` and ``runtime.md`` into ``out`` when given."""
    p = SIZES[size]
    t0 = time.perf_counter()
    res: dict = {"size": size, "cpus": os.cpu_count(), "load_avg_start": os.getloadavg()}
    _log("stages (one core)")
    res["stages"] = stage_benches(p["repeats"])
    _log("depth backends")
    res["depth"] = depth_benches(p["depth_backends"], p["depth_repeats"])
    _log("map level")
    res["map"] = map_benches(p["assembly_points"], p["submap_opt_repeats"])
    _log("real-run breakdown")
    res["real_run"] = real_run_breakdown(p["real_frames"], p["real_resolution"], p["real_mvs"])
    _log("cost per submap (one core)")
    res["cost"] = submap_cost(p["real_frames"], p["real_resolution"])
    _log("server memory")
    res["server_memory"] = server_memory(p["server_points"])
    res["load_avg_end"] = os.getloadavg()
    res["seconds"] = time.perf_counter() - t0
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "runtime.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
        (out / "runtime.md").write_text(markdown(res))
    return res


def _ms(x: float) -> str:
    return f"{1e3 * x:.1f} ms"


def markdown(res: dict) -> str:
    """The runtime tables of docs/benchmarks.md (issues 3, 4, 5 and the paper's runtime table)."""
    st = res["stages"]
    fs, fb, fu = st["frame_scale"], st["filter_backproject"], st["fusion"]
    ok = lambda v, lim: "met" if v <= lim else "MISSED"  # noqa: E731
    L = ["**Issue 3: stages of one 6-frame 504x378 submap, one core** (median wall / median process CPU)", "",
         "| stage | target | paper (laptop GPU) | measured | |", "|---|---|---|---|---|",
         f"| frame-scale optimization ({fs['n_matches']} matches, {fs['pairs']} pairs) | ≤ 10 ms | 47 ms | "
         f"{fs['median_ms']:.1f} ms / {fs['cpu_median_ms']:.1f} ms CPU | {ok(fs['cpu_median_ms'], 10)} |",
         f"| confidence filter + back-projection ({fb['points']} points) | ≤ 30 ms | — | {fb['median_ms']:.1f} ms / "
         f"{fb['cpu_median_ms']:.1f} ms CPU | {ok(fb['cpu_median_ms'], 30)} |",
         f"| fusion ({fu['n_input']} → {fu['n_points']} points) | ≤ 60 ms | 101 ms | {_ms(fu['fuse_median_s'])} / "
         f"{_ms(fu['fuse_cpu_median_s'])} CPU (best {_ms(fu['fuse_cpu_min_s'])}) | "
         f"{ok(fu['fuse_cpu_median_s'] * 1e3, 60)} |"]
    for key, label in (("matching_analytic", "analytic room"), ("matching_7scenes", "7-Scenes")):
        if key in st:
            m = st[key]
            L.append(f"| matching, {label} (SIFT {m['keypoints_per_frame']:.0f} kp/frame, {m['pairs']} pairs, "
                     f"{m['matches_per_pair']:.0f} raw matches/pair) | separate | 320 ms (LightGlue) | "
                     f"{_ms(m['total_median_s'])}: extract {_ms(m['extract_total']['median_s'])}, match "
                     f"{_ms(m['match_all_pairs']['median_s'])}, verify {_ms(m['verify_all_pairs']['median_s'])} | |")
    L += ["", "**Issue 4: depth backends, seconds per 6-frame batch (640x480 analytic frames), all cores**", "",
          "| backend | grid | median s | min s | build s | median relative depth error |", "|---|---|---|---|---|---|"]
    for r in res["depth"]:
        if "error" in r:
            L.append(f"| {r['backend']} | {r.get('resolution')} | unavailable: {r['error']} | | | |")
            continue
        err = f"{100 * r['median_rel_error']:.2f} %" if "median_rel_error" in r else "— (random weights)"
        L.append(f"| {r['backend']} | {r['grid'][0]}x{r['grid'][1]} | {r['median_s']:.2f} | {r['min_s']:.2f} | "
                 f"{r['build_s']:.2f} | {err} |")
    mp, sm = res["map"], res["server_memory"]
    so, asm = mp["submap_opt"], mp["assembly"]
    L += ["", "**Issue 5: map level** (min over repeats; wall / process CPU)", "",
          "| figure | target | paper | measured | |", "|---|---|---|---|---|",
          f"| window optimization (3 submaps, 1000 pts/overlap) | ≤ 10 ms | 122 ms per submap | "
          f"{_ms(so['window3_wall_s'])} / {_ms(so['window3_cpu_s'])} CPU | {ok(so['window3_cpu_s'] * 1e3, 10)} |",
          f"| window of 10 submaps | — | — | {_ms(so['window10_wall_s'])} / {_ms(so['window10_cpu_s'])} CPU | |",
          f"| global optimization, 500 submaps | ≤ 1 s | — | {so['global500_wall_s']:.3f} s / "
          f"{so['global500_cpu_s']:.3f} s CPU | {ok(so['global500_cpu_s'], 1)} |",
          f"| global map assembly, {asm['n_points'] / 1e6:.1f} M points (cold, voxel 2 cm) | ≤ 3 s | — | "
          f"{asm['cold_wall_s']:.2f} s / {asm['cold_cpu_s']:.2f} s CPU | {ok(asm['cold_wall_s'], 3)} |",
          f"| … warm / 10 % of submaps moved / no voxel | — | — | {asm['warm_wall_s']:.2f} / "
          f"{asm['moved10pct_wall_s']:.2f} / {asm['no_voxel_wall_s']:.2f} s | |",
          f"| stored map (binary PLY) | ≤ 20 B/point | — | {mp['ply']['bytes_per_point']:.1f} B/point | "
          f"{ok(mp['ply']['bytes_per_point'], 20)} |",
          f"| server peak RSS, {sm['points'] / 1e6:.1f} M point map assembled + served ({sm['submaps']} submaps) | "
          f"≤ 2 GB | — | {sm['peak_rss_mib']:.0f} MiB (idle {sm['idle']['vmrss_mib']:.0f} MiB; "
          f"{sm['assemble_and_serve_s']:.1f} s assembled, {sm['cached_serve_s']:.1f} s cached) | "
          f"{ok(sm['peak_rss_mib'], 2048)} |"]
    rr = res["real_run"]
    up = rr["uploaded"]["stage_seconds"]
    grid = [r for r in res["depth"] if "median_s" in r and max(r["grid"]) == rr["resolution"]]
    depth_alt = {r["backend"]: r["median_s"] for r in grid}
    depth_alt["uploaded"] = up.get("depth", 0.0) + up.get("depth_prepare", 0.0)
    L += ["", f"**Runtime per 6-frame submap (the paper's table)**: {rr['source']}, {rr['frames']} frames, every frame "
          f"a keyframe, processing resolution {rr['resolution']}, through the service's job code with uploaded Kinect "
          "depth (mean wall s per submap on this shared 2-core CPU). Depth of the other backends: the depth "
          "benchmark above at the same grid; submap opt: the 3-submap window above.", "",
          "| stage | paper (RTX PRO 3000) | this CPU |", "|---|---|---|",
          "| depth | 0.93 (DA3) | " + ", ".join(f"{k}: {v:.2f}" for k, v in depth_alt.items()) + " |",
          f"| matching | 0.32 (LightGlue) | {up.get('matching', 0.0):.3f} (SIFT) |",
          f"| frame opt | 0.047 | {up.get('frame_opt', 0.0):.3f} |",
          f"| depth correction + re-solve + denoise (issue 12) | — | "
          f"{sum(up.get(k, 0.0) for k in ('depth_correction', 'frame_resolve', 'denoise')):.3f} |",
          f"| fusion | 0.10 | {up.get('fusion', 0.0):.3f} |",
          f"| prepare + filter | — | {up.get('prepare', 0.0) + up.get('filter', 0.0):.3f} |",
          f"| submap opt | 0.12 | {so['window3_wall_s']:.3f} |"]
    rest = sum(up.get(k, 0.0) for k in NON_DEPTH_STAGES) + so["window3_wall_s"]
    L.append("| total | 1.5 | " + ", ".join(f"with {k}: {v + rest:.2f}" for k, v in depth_alt.items()) + " |")
    if "cost" in res:
        L += ["", cost_markdown(res["cost"])]
    L.append(f"\nLoad average {res['load_avg_start'][0]:.1f} at the start, {res['load_avg_end'][0]:.1f} at the end; "
             f"{res['seconds']:.0f} s in all.")
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="scarf runtime benchmarks")
    ap.add_argument("--stages-only", help="run only the one-core stage benchmarks and write their JSON here")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--size", choices=sorted(SIZES), default="default")
    ap.add_argument("--out", help="folder for runtime.json / runtime.md")
    ap.add_argument("--cost-only", help="run only the issue-12 cost part (one core) and write its JSON here")
    ap.add_argument("--frames", type=int, default=31, help="frames of the cost part's real run")
    ap.add_argument("--resolution", type=int, default=504, help="processing resolution of the cost part")
    ap.add_argument("--quiet", action="store_true", help="write the JSON only (the parent prints the table)")
    ap.add_argument("--glibc-allocator", action="store_true",
                    help="cost part with glibc's default allocator instead of the one scarf commands set")
    args = ap.parse_args(argv)
    if args.cost_only:
        cost = submap_cost(args.frames, args.resolution, scarf_allocator=not args.glibc_allocator)
        Path(args.cost_only).write_text(json.dumps(cost, default=float))
        if not args.quiet:
            print(cost_markdown(cost))
        return 0
    if args.stages_only:
        Path(args.stages_only).write_text(json.dumps(_stage_benches_here(args.repeats), default=float))
        return 0
    res = bench_runtime(args.size, Path(args.out) if args.out else None)
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
