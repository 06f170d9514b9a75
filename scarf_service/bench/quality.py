"""``scarf bench quality``: the paper's ablation (global reconstruction, GT poses) and the chunk-wise table.

What runs (every map goes through the service's own job code: ``MapService`` with the embedded queue and a
data directory, as ``scarf serve`` and ``scarf map`` run it; see ``map_frames``):

1. Ablation (the paper's Table "global reconstruction, batch size 6", and the same at 11): on the synthetic
   scenes and on 7-Scenes, the ground-truth depth (exact rendered depth; Kinect depth on 7-Scenes) is corrupted
   **per batch** by the GFM error simulator (``sim.gfm.simulate_gfm_depth``, batch-size dependent levels) and
   uploaded with its confidence; the mapper gets GT poses; every batch is a submap (``keyframe_selection=all``,
   the frames are pre-spaced). Rows: direct aggregation (frame opt, submap opt and fusion off), w/o frame opt,
   w/o submap opt, w/o fusion, full. Metrics: the union of all submaps in the world frame (no alignment: GT
   poses), 25th-percentile confidence filter, voxel 2 cm (10 cm for the open scene), against GT.
2. Chunk-wise (10 m chunks of GT travel, 3 cm): the full pipeline with each depth source available here:
   uploaded GFM-corrupted depth (the ablation's full row at batch 6), MVS (plane sweep on the SLAM poses),
   raw Kinect depth (7-Scenes). Per chunk Sim(3) + ICP (``eval.chunks.evaluate_chunks``).

Ground truth: GT depth of every uploaded frame back-projected with the GT poses (``eval.recon.backproject_frames``,
every ``gt_stride``-th pixel), each GT point tagged with its frame (per-chunk GT). Per-point frame indices of
the reconstruction: the anchor (middle) keyframe of the point's submap.

The overlap frame of two submaps is uploaded once, so with uploaded depth both submaps see the same depth map
for it: the corruption of a batch is applied to its frames not already uploaded with the previous batch.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.datasets.base import FrameRecord
from scarf_service.eval.chunks import evaluate_chunks
from scarf_service.eval.recon import (
    VOXEL_INDOOR,
    VOXEL_OUTDOOR,
    backproject_frames,
    confidence_mask,
    nearest_distances,
    recon_metrics,
    voxel_downsample,
)

SEVEN_SCENES_DIR = Path(os.environ.get("SCARF_7SCENES", Path(__file__).resolve().parents[3] / "shared" / "data"
                                       / "7scenes-redkitchen"))
TENANT = "default"
CHUNK_LENGTH_M = 10.0
THRESHOLD_M = 0.03

#: Ablation rows -> MapConfig switches (the paper's row names).
ABLATION_ROWS: dict[str, dict[str, bool]] = {
    "direct aggregation": {"frame_scale_opt": False, "submap_scale_opt": False, "point_fusion": False},
    "w/o frame opt": {"frame_scale_opt": False},
    "w/o submap opt": {"submap_scale_opt": False},
    "w/o fusion": {"point_fusion": False},
    "full": {},
}


@dataclass(frozen=True)
class SceneSpec:
    """A benchmark scene: ``source`` a dataset source, the first ``frames`` frames uploaded, ``gt_stride``
    pixel stride of the GT back-projection, ``voxel`` evaluation voxel (m)."""

    name: str
    source: str
    frames: int
    gt_stride: int = 2
    voxel: float = VOXEL_INDOOR
    real: bool = False


@dataclass(frozen=True)
class QualitySize:
    """What one ``--size`` runs. ``mvs``: scene -> number of leading frames mapped with MVS depth (when fewer
    than the scene's, a real scene is also mapped with raw sensor depth on the same frames)."""

    scenes: tuple[SceneSpec, ...]
    batch_sizes: tuple[int, ...]
    resolution: int
    mvs: dict[str, int]
    error_map_scenes: tuple[str, ...]


def _synthetic(layout: str, loop_frames: int, frames: int, w: int = 320, h: int = 240, **kw: Any) -> SceneSpec:
    return SceneSpec(layout, f"synthetic:{layout}?frames={loop_frames}&seed=0&width={w}&height={h}&depth=gt",
                     frames, **kw)


SIZES: dict[str, QualitySize] = {
    "small": QualitySize(
        scenes=(_synthetic("room", 45, 11),),
        batch_sizes=(6,), resolution=252, mvs={}, error_map_scenes=("room",)),
    "default": QualitySize(
        scenes=(_synthetic("room", 45, 45),  # the whole 9 m loop, 0.2 m apart
                _synthetic("corridor", 232, 41),  # 10 m of the corridor, 0.25 m apart
                _synthetic("open", 374, 41, voxel=VOXEL_OUTDOOR),  # 12 m of the open loop, 0.3 m apart
                SceneSpec("7scenes", f"{SEVEN_SCENES_DIR}?stride=7", 46, gt_stride=4, real=True)),  # 0.7 s apart
        batch_sizes=(6, 11), resolution=252, mvs={"room": 45, "corridor": 41, "open": 41, "7scenes": 46},
        error_map_scenes=("room", "corridor", "open", "7scenes")),
}


# -- mapping through the service ---------------------------------------------------------------------------
@dataclass
class MapRun:
    """One mapped sequence. points (P, 3) float64 world frame, colors (P, 3) uint8, confidence (P,),
    frame_index (P,) int64 (anchor keyframe of the point's submap, index into the uploaded frames),
    submaps: the service's submap records (dicts, done ones), seconds: wall time of the run."""

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray
    frame_index: np.ndarray
    submaps: list[dict]
    seconds: float
    failed: int = 0
    #: False for uploaded sensor depth without confidence: every input pixel has the same confidence, so the
    #: percentile filter would only drop the points fusion did not merge (as ``scarf eval`` does: no filter)
    confidence_filter: bool = True

    def stage_seconds(self) -> dict[str, float]:
        """Mean seconds per submap of every timed stage."""
        acc: dict[str, list[float]] = {}
        for s in self.submaps:
            for k, v in (s.get("timings") or {}).items():
                acc.setdefault(k, []).append(float(v))
        return {k: float(np.mean(v)) for k, v in acc.items()}

    def feature_use(self) -> dict[str, float]:
        """Mean keyframes per submap whose features were extracted / reused (the records' ``features``)."""
        use = [(s.get("diagnostics") or {}).get("features") or {} for s in self.submaps]
        return {k: float(np.mean([u.get(k, 0) for u in use])) if use else 0.0 for k in ("extracted", "reused")}

    def stage_cpu_seconds(self) -> dict[str, float]:
        """Mean CPU seconds of the building thread per submap of every timed stage (the records'
        ``diagnostics.cpu_seconds``; ``time.thread_time``)."""
        acc: dict[str, list[float]] = {}
        for s in self.submaps:
            for k, v in ((s.get("diagnostics") or {}).get("cpu_seconds") or {}).items():
                acc.setdefault(k, []).append(float(v))
        return {k: float(np.mean(v)) for k, v in acc.items()}


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, np.float32))
    return buf.getvalue()


def map_frames(frames: list[FrameRecord], work: Path, config: dict, *, name: str = "bench",
               workers: int | None = None) -> MapRun:
    """Upload ``frames`` in order through ``MapService.add_keyframe`` (JPEG image; depth in metres and
    confidence as float32 .npy parts when the frame has them), flush, wait for every job, read the submaps
    back (world frame). ``work``: a fresh folder for the data directory. Same job code as ``scarf serve``.
    ``workers``: embedded worker threads (None: the settings' default)."""
    from scarf_service.client import keyframe_parts
    from scarf_service.compose import embedded
    from scarf_service.config import load_settings
    from scarf_service.io.ply import read_ply
    from scarf_service.schemas import KeyframeMeta

    work.mkdir(parents=True, exist_ok=True)
    extra = {} if workers is None else {"embedded_workers": workers}
    settings = load_settings(data_dir=work / "data", redis_url=None, api_keys=None, api_keys_file=None, **extra)
    t0 = time.perf_counter()
    index = {f.keyframe_id: k for k, f in enumerate(frames)}
    with embedded(settings) as app:
        svc = app.service
        rec = svc.create_map(TENANT, name, config)
        for f in frames:
            parts = keyframe_parts(f, jpeg=True, with_depth=False)
            meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
            depth = _npy(f.depth) if f.depth is not None else None
            conf = _npy(f.confidence) if depth is not None and f.confidence is not None else None
            svc.add_keyframe(TENANT, rec.map_id, f.keyframe_id, meta, parts["image"][1], depth, conf)
        svc.flush(TENANT, rec.map_id)
        svc.queue.join(timeout=3600)
        subs = [s.model_dump() for s in svc.submaps(TENANT, rec.map_id)]
        pts, cols, confs, fids = [], [], [], []
        for s in subs:
            if s["state"] != "done":
                continue
            p, c, w = read_ply(svc.submap_ply(TENANT, rec.map_id, s["submap_id"]))
            pts.append(p.astype(np.float64))
            cols.append(c)
            confs.append(w)
            fids.append(np.full(len(p), index[s["anchor_keyframe_id"]], np.int64))
        seconds = time.perf_counter() - t0
    done = [s for s in subs if s["state"] == "done"]
    filt = not (config.get("depth_source") == "uploaded" and all(f.confidence is None for f in frames))
    if not pts:
        return MapRun(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), np.zeros(0, np.int64),
                      done, seconds, failed=len(subs), confidence_filter=filt)
    return MapRun(np.concatenate(pts), np.concatenate(cols), np.concatenate(confs), np.concatenate(fids), done,
                  seconds, failed=len(subs) - len(done), confidence_filter=filt)


# -- scenes, corruption, ground truth ------------------------------------------------------------------------
@dataclass
class LoadedScene:
    """Frames (GT poses given to the mapper, depth = GT depth), GT points (M, 3) with frame index (M,)."""

    spec: SceneSpec
    frames: list[FrameRecord]
    gt_points: np.ndarray
    gt_frame_index: np.ndarray
    T_gt: np.ndarray
    extra: dict = field(default_factory=dict)
    _gt_vox: np.ndarray | None = None

    def prefix(self, n: int) -> LoadedScene:
        """The scene cut to its first ``n`` frames (GT points of those frames only)."""
        keep = self.gt_frame_index < n
        return LoadedScene(self.spec, self.frames[:n], self.gt_points[keep], self.gt_frame_index[keep],
                           self.T_gt[:n], {**self.extra, "frames": n})

    def gt_voxelized(self) -> np.ndarray:
        """The GT points voxel-downsampled with the scene's evaluation voxel (cached)."""
        if self._gt_vox is None:
            self._gt_vox = voxel_downsample(self.gt_points, self.spec.voxel)
        return self._gt_vox


def load_scene(spec: SceneSpec) -> LoadedScene:
    """Read / render the first ``spec.frames`` frames; the mapper's poses are set to GT."""
    from scarf_service.datasets.loader import load_dataset

    ds = load_dataset(spec.source)
    n = min(spec.frames, len(ds))
    frames = []
    for i in range(n):
        f = ds.frame(i)
        assert f.depth_gt is not None and f.T_world_cam_gt is not None
        frames.append(dataclasses.replace(f, T_world_cam=f.T_world_cam_gt.copy(), depth=f.depth_gt, confidence=None))
    D = np.stack([f.depth_gt for f in frames])  # type: ignore[misc]
    T_gt = np.stack([f.T_world_cam_gt for f in frames])  # type: ignore[misc]
    G, gfi = backproject_frames(D, frames[0].camera.K, T_gt, stride=spec.gt_stride)
    travel = float(np.sum(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1)))
    return LoadedScene(spec, frames, G, gfi, T_gt, {"travel_m": travel, "gt_points": len(G)})


def batch_starts(n: int, batch_size: int, overlap: int = 1) -> list[int]:
    """First frame of every batch when every frame is a keyframe (batches of ``batch_size``, ``overlap``
    shared): 0, B-1, 2(B-1), ... while a batch has at least 2 frames."""
    step = batch_size - overlap
    return [s for s in range(0, n, step) if n - s >= 2]


def corrupt_per_batch(frames: list[FrameRecord], batch_size: int, seed: int) -> list[FrameRecord]:
    """Frames with depth/confidence from ``simulate_gfm_depth`` applied to each batch's GT depth (levels of a
    GFM run on ``batch_size`` frames); a frame shared with the previous batch keeps that batch's depth."""
    from scarf_service.sim.gfm import simulate_gfm_depth

    D = np.stack([f.depth_gt for f in frames])  # type: ignore[misc]
    out: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(frames)
    for k, s in enumerate(batch_starts(len(frames), batch_size)):
        idx = list(range(s, min(s + batch_size, len(frames))))
        d, c = simulate_gfm_depth(D[idx], seed=seed * 10_007 + k, batch_size=batch_size)
        for j, i in enumerate(idx):
            if out[i] is None:
                out[i] = (d[j], c[j])
    return [dataclasses.replace(f, depth=o[0], confidence=o[1]) for f, o in zip(frames, out, strict=True)
            if o is not None]


# -- evaluation ----------------------------------------------------------------------------------------------
def evaluate_run(run: MapRun, scene: LoadedScene, *, chunks: bool = True) -> dict:
    """Global metrics (GT frame, no alignment) and, with ``chunks``, the chunk-wise evaluation."""
    v = scene.spec.voxel
    conf = run.confidence if run.confidence_filter else None
    g = recon_metrics(run.points, scene.gt_voxelized(), threshold=THRESHOLD_M, confidence=conf, voxel=v,
                      gt_voxel=None)
    out: dict = {"global": g.to_dict(), "confidence_filter": run.confidence_filter, "points": len(run.points),
                 "submaps": len(run.submaps),
                 "failed_submaps": run.failed, "seconds": run.seconds, "stage_seconds": run.stage_seconds(),
                 "submap_scales": [s.get("scale") for s in run.submaps]}
    if chunks and len(run.points):
        ev = evaluate_chunks(run.points, run.frame_index, scene.T_gt, scene.T_gt, scene.gt_points,
                             gt_frame_index=scene.gt_frame_index, confidence=conf,
                             chunk_length=CHUNK_LENGTH_M, threshold=THRESHOLD_M, voxel=v, include_global=False)
        out["chunks"] = ev.to_dict()
    return out


def distances_for_plot(run: MapRun, scene: LoadedScene) -> tuple[np.ndarray, np.ndarray]:
    """Confidence-filtered, voxelized points (P, 3) and their distance (P,) to the GT points (voxelized the
    same way): what the metrics see."""
    v = scene.spec.voxel
    p = run.points[confidence_mask(run.confidence)] if run.confidence_filter else run.points
    p = voxel_downsample(p, v)
    return p, nearest_distances(p, scene.gt_voxelized())


# -- the benchmark -------------------------------------------------------------------------------------------
def _config(batch_size: int, resolution: int, **switches: Any) -> dict:
    return {"batch_size": batch_size, "keyframe_selection": "all", "processing_resolution": resolution,
            "depth_source": "uploaded", **switches}


def _log(msg: str) -> None:
    print(f"[bench quality {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def bench_quality(size: str = "default", out: Path | None = None, *, work: Path | None = None,
                  seed: int = 0) -> dict:
    """Run the ablation and chunk-wise benchmarks of ``size`` (``SIZES``); write ``quality.json``,
    ``quality.md`` and PNG plots into ``out`` (when given). Returns the results dict."""
    from scarf_service.bench import plots

    spec = SIZES[size]
    tmp = tempfile.TemporaryDirectory(prefix="scarf-bench-quality-") if work is None else None
    root = Path(tmp.name) if tmp else Path(work)  # type: ignore[arg-type]
    t_start, c_start = time.perf_counter(), time.process_time()
    res: dict = {"size": size, "resolution": spec.resolution, "batch_sizes": list(spec.batch_sizes),
                 "rows": list(ABLATION_ROWS), "scenes": {}, "ablation": {}, "chunkwise": {}, "plots": []}
    k = 0
    try:
        for sc in spec.scenes:
            t0 = time.perf_counter()
            scene = load_scene(sc)
            res["scenes"][sc.name] = {"source": sc.source, "frames": len(scene.frames), "voxel": sc.voxel,
                                      "load_s": time.perf_counter() - t0, **scene.extra}
            _log(f"{sc.name}: {len(scene.frames)} frames, {scene.extra['travel_m']:.1f} m, "
                 f"{len(scene.gt_points)} GT points")
            plot_runs: dict[str, MapRun] = {}
            for B in spec.batch_sizes:
                corrupted = corrupt_per_batch(scene.frames, B, seed)
                for row, switches in ABLATION_ROWS.items():
                    k += 1
                    run = map_frames(corrupted, root / f"run{k:03d}", _config(B, spec.resolution, **switches),
                                     name=f"{sc.name} B{B} {row}")
                    m = evaluate_run(run, scene, chunks=(row == "full" and B == 6))
                    res["ablation"].setdefault(f"B{B}", {}).setdefault(sc.name, {})[row] = m
                    g = m["global"]
                    _log(f"{sc.name} B={B} {row}: P {g['precision']:.3f} E {100 * g['error']:.2f} cm "
                         f"R {g['recall']:.3f} ({run.seconds:.0f} s, {len(run.submaps)} submaps)")
                    if B == 6 and row in ("direct aggregation", "full"):
                        plot_runs[row] = run
                    if row == "full" and B == 6:
                        res["chunkwise"].setdefault(sc.name, {})["uploaded GFM-corrupted"] = m
            if sc.real:  # raw sensor depth, no confidence
                k += 1
                run = map_frames(scene.frames, root / f"run{k:03d}", _config(6, spec.resolution),
                                 name=f"{sc.name} kinect")
                res["chunkwise"][sc.name]["raw Kinect"] = m = evaluate_run(run, scene)
                _log(f"{sc.name} raw Kinect: {m['chunks']['mean']} ({run.seconds:.0f} s)")
            if sc.name in spec.mvs:
                n = spec.mvs[sc.name]
                part = scene.prefix(n)
                k += 1
                no_depth = [dataclasses.replace(f, depth=None, confidence=None) for f in part.frames]
                run = map_frames(no_depth, root / f"run{k:03d}", _config(6, spec.resolution, depth_source="mvs"),
                                 name=f"{sc.name} mvs")
                label = "mvs" if n >= len(scene.frames) else f"mvs (first {n} frames)"
                res["chunkwise"][sc.name][label] = m = evaluate_run(run, part)
                _log(f"{sc.name} mvs: {m['chunks']['mean']} ({run.seconds:.0f} s)")
                if sc.real and n < len(scene.frames):
                    k += 1
                    run = map_frames(part.frames, root / f"run{k:03d}", _config(6, spec.resolution),
                                     name=f"{sc.name} kinect prefix")
                    res["chunkwise"][sc.name][f"raw Kinect (first {n} frames)"] = evaluate_run(run, part)
            if out is not None and sc.name in spec.error_map_scenes and len(plot_runs) == 2:
                panels = [(f"{row} (batch 6)", *distances_for_plot(r, scene)) for row, r in plot_runs.items()]
                p = plots.error_map(Path(out) / f"quality_errormap_{sc.name}.png", panels,
                                    title=f"{sc.name}: GFM-simulated depth, GT poses")
                res["plots"].append(p.name)
    finally:
        if tmp:
            tmp.cleanup()
    res["seconds"] = time.perf_counter() - t_start
    res["cpu_seconds"] = time.process_time() - c_start  # this process: the embedded workers run in it
    res["load_avg"] = os.getloadavg()
    res["targets"] = check_targets(res)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for B in spec.batch_sizes:
            p = plots.ablation_bars(out / f"quality_ablation_b{B}.png",
                                    {s: {r: m["global"] for r, m in rows.items()}
                                     for s, rows in res["ablation"][f"B{B}"].items()},
                                    list(ABLATION_ROWS), title=f"ablation, batch size {B} (GT poses)")
            res["plots"].append(p.name)
        runs = [(f"{s} {src}", m["chunks"]["chunks"]) for s, srcs in res["chunkwise"].items()
                for src, m in srcs.items() if "chunks" in m]
        p = plots.chunk_error_bars(out / "quality_chunks.png", runs, title="chunk-wise (10 m, 3 cm), full pipeline")
        res["plots"].append(p.name)
        (out / "quality.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
        (out / "quality.md").write_text(markdown(res))
    return res


# -- targets and tables --------------------------------------------------------------------------------------
def check_targets(res: dict) -> dict:
    """Issue 6's targets per batch size: full vs direct aggregation per scene (precision +10 points, error
    -25 %), and for each stage a scene where removing it lowers precision or raises error."""
    out: dict = {}
    for bkey, scenes in res["ablation"].items():
        per_scene = {}
        for s, rows in scenes.items():
            if "full" not in rows or "direct aggregation" not in rows:
                continue
            f, d = rows["full"]["global"], rows["direct aggregation"]["global"]
            gain = f["precision"] - d["precision"]
            red = 1 - f["error"] / d["error"] if d["error"] > 0 and np.isfinite(d["error"]) else float("nan")
            per_scene[s] = {"precision_gain": gain, "error_reduction": red,
                            "precision_met": bool(gain >= 0.10), "error_met": bool(red >= 0.25)}
        stages = {}
        for row in ("w/o frame opt", "w/o submap opt", "w/o fusion"):
            worse = [s for s, rows in scenes.items() if row in rows and "full" in rows
                     and (rows[row]["global"]["precision"] < rows["full"]["global"]["precision"]
                          or rows[row]["global"]["error"] > rows["full"]["global"]["error"])]
            stages[row] = {"costs_accuracy_in": worse, "met": bool(worse)}
        out[bkey] = {"scenes": per_scene, "stages": stages}
    return out


def _pe(m: dict) -> str:
    return f"{100 * m['precision']:.1f} / {100 * m['error']:.2f} / {100 * m['recall']:.1f}"


def markdown(res: dict) -> str:
    """The tables of docs/benchmarks.md (ablation per batch size, targets, chunk-wise, timings)."""
    lines: list[str] = []
    scenes = list(res["scenes"])
    for bkey, per in res["ablation"].items():
        lines += [f"**Batch size {bkey[1:]}** — precision (%) / error (cm) / recall (%), global map, GT poses", "",
                  "| method | " + " | ".join(scenes) + " |", "|---|" + "---|" * len(scenes)]
        for row in res["rows"]:
            cells = [_pe(per[s][row]["global"]) if row in per.get(s, {}) else "-" for s in scenes]
            lines.append(f"| {row} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["**Targets** (full vs direct aggregation: precision ≥ +10 points, error ≥ 25 % lower; each stage's "
              "removal costs accuracy somewhere)", "", "| batch | scene | precision gain (points) | error reduction |",
              "|---|---|---|---|"]
    for bkey, t in res["targets"].items():
        for s, v in t["scenes"].items():
            lines.append(f"| {bkey[1:]} | {s} | {100 * v['precision_gain']:+.1f} "
                         f"({'met' if v['precision_met'] else 'MISSED'}) | {100 * v['error_reduction']:.0f} % "
                         f"({'met' if v['error_met'] else 'MISSED'}) |")
    lines.append("")
    lines += ["| batch | stage removed | worse than full (P lower or E higher) in |", "|---|---|---|"]
    for bkey, t in res["targets"].items():
        for row, v in t["stages"].items():
            lines.append(f"| {bkey[1:]} | {row} | {', '.join(v['costs_accuracy_in']) or 'MISSED: none'} |")
    lines += ["", "**Chunk-wise** (10 m of GT travel, Sim(3) + ICP per chunk, 3 cm), full pipeline, batch 6", "",
              "| scene | depth source | chunks | precision % | error cm | recall % | global map, no alignment: P % / "
              "E cm / R % | submaps | s per submap (depth / matching / fusion) |", "|---" * 9 + "|"]
    for s, srcs in res["chunkwise"].items():
        for src, m in srcs.items():
            if "chunks" not in m:
                continue
            c = m["chunks"]["mean"]
            st = m["stage_seconds"]
            lines.append(f"| {s} | {src} | {len(m['chunks']['chunks'])} | {100 * c['precision']:.1f} | "
                         f"{100 * c['error']:.2f} | {100 * c['recall']:.1f} | {_pe(m['global'])} | {m['submaps']} | "
                         f"{st.get('depth', 0):.2f} / {st.get('matching', 0):.2f} / {st.get('fusion', 0):.2f} |")
    lines += ["", f"Total {res['seconds']:.0f} s wall, {res['cpu_seconds']:.0f} s CPU of the benchmark process "
              f"(load average {res['load_avg'][0]:.1f} at the end), processing resolution {res['resolution']}."]
    return "\n".join(lines) + "\n"
