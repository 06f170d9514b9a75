"""``scarf bench generalization`` (issue 12): held-out scenes and depth-error models the engine was not tuned on.

For each scene kind (``bench.worlds``: closeup, room, rotation, flat, open; own ray caster) × depth-error model
(``sim.depth_errors``: gfm_tilt, uninformative, affine_warp, heavy_tail) × seed, the frames (true poses,
corrupted depth and confidence drawn per batch of 6, a shared frame keeps its first batch's depth) are mapped
through the service's own job code (``bench.quality.map_frames``: ``MapService.add_keyframe``, embedded queue)
with ``{"batch_size": 6, "keyframe_selection": "all", "processing_resolution": 252, "depth_source": "uploaded"}``
plus the ablation switches of each row. Evaluation against the exact surface (every frame's true depth
back-projected, every 2nd pixel, voxelized like the map):

(a) ``union``: the union of the submaps as ``map_frames`` returns them, with **no** confidence filter of our own
    (the product must filter itself), voxel 2 cm (10 cm for ``open``), precision / recall at 3 cm, mean error;
(b) ``fused``: the service's own fused global map (``MapService.fused_map``: its confidence filter and voxel
    grid), scored the same way, for the rows in ``fused_rows``;
(c) per-frame scale diagnostics: for every frame of every done submap, the effective correction
    c = frame scale × submap scale against the injected true scale s (depth ≈ s · D): |log s| before and
    |log(s · c)| after (mean and worst), and how many frames kept a frame scale of exactly 1 (uncorrected).

Reported per (kind, model, row): mean and WORST seed of precision, error and recall. No figure here is a target:
the benchmark only measures.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.bench import worlds
from scarf_service.bench.generalization_args import GENERALIZATION_HELP, add_generalization_arguments
from scarf_service.bench.quality import ABLATION_ROWS, TENANT, map_frames
from scarf_service.bench.worlds import KINDS, WorldSequence, make_world
from scarf_service.datasets.base import FrameRecord
from scarf_service.eval.recon import recon_metrics, voxel_downsample
from scarf_service.sim.depth_errors import MODELS, corrupt_batches

THRESHOLD_M = 0.03
BATCH_SIZE = 6
ROW_ALIASES: dict[str, str] = {"full": "full", "direct": "direct aggregation",
                               "direct aggregation": "direct aggregation",
                               "noframe": "w/o frame opt", "w/o frame opt": "w/o frame opt",
                               "nosubmap": "w/o submap opt", "w/o submap opt": "w/o submap opt",
                               "nofusion": "w/o fusion", "w/o fusion": "w/o fusion"}
MAIN_ROWS = ("direct aggregation", "full")
DC_ROW = "full, depth correction "
"""Rows ``dc=MODE`` (``dc=off``, ``dc=tilt``, ...): the full pipeline with ``depth_correction`` set to MODE whatever the
default, run on every seed like the main rows (before/after of ``engine.depth_correction`` on the same code)."""
SET_ROW = "full, set "
"""Rows ``set:KEY=VALUE+KEY=VALUE`` (e.g. ``set:frame_scale_resolve=false``): the full pipeline with those ``MapConfig``
fields (values read as JSON, else as strings), on every seed like the main rows (an ablation of one switch)."""


DN_ROW = "full, denoise "
"""Rows ``dn=on`` / ``dn=off``: the full pipeline with ``denoise`` on or off whatever the default (``engine.denoise``),
run on every seed like the main rows."""


def row_switches(row: str) -> dict:
    """The ``MapConfig`` switches of a row name (``ABLATION_ROWS``, a depth-correction or a denoise row)."""
    if row.startswith(DC_ROW):
        return {"depth_correction": row[len(DC_ROW):]}
    if row.startswith(SET_ROW):
        out: dict = {}
        for item in row[len(SET_ROW):].split("+"):
            key, _, value = item.partition("=")
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError:
                out[key] = value
        return out
    if row.startswith(DN_ROW):
        return {"denoise": row[len(DN_ROW):] == "on"}
    return ABLATION_ROWS[row]


def _row_name(alias: str) -> str:
    if alias.startswith("dc="):
        return DC_ROW + alias[3:]
    if alias.startswith("set:"):
        return SET_ROW + alias[4:]
    if alias in ("dn=on", "dn=off"):
        return DN_ROW + alias[3:]
    return ROW_ALIASES[alias]
ABLATION_ONLY = ("w/o frame opt", "w/o submap opt", "w/o fusion")


@dataclass(frozen=True)
class GenSize:
    """What one ``--size`` runs: ``frames`` per sequence, ``seeds`` per kind, the main ``rows`` on every seed
    and the ``ablation_rows`` on the first ``ablation_seeds`` seeds; ``fused_rows`` also get the fused map."""

    frames: int
    seeds: int
    kinds: tuple[str, ...]
    models: tuple[str, ...]
    rows: tuple[str, ...] = MAIN_ROWS
    ablation_rows: tuple[str, ...] = ABLATION_ONLY
    ablation_seeds: int = 3
    fused_rows: tuple[str, ...] = ("full",)
    width: int = 320
    height: int = 240
    resolution: int = 252


SIZES: dict[str, GenSize] = {
    "small": GenSize(frames=11, seeds=1, kinds=("closeup", "room"), models=("gfm_tilt", "uninformative"),
                     ablation_seeds=0),
    "default": GenSize(frames=21, seeds=10, kinds=KINDS, models=tuple(MODELS), ablation_seeds=2),
}


def _log(msg: str) -> None:
    print(f"[bench generalization {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# -- worlds (rendered once, cached on disk: the renderer does not change with the engine) -----------------------
def _world_version() -> str:
    src = Path(worlds.__file__).read_bytes()
    return hashlib.sha256(src).hexdigest()[:12]


def default_cache_dir() -> Path:
    """``$SCARF_WORLD_CACHE`` or ``~/.cache/scarf/worlds``."""
    env = os.environ.get("SCARF_WORLD_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "scarf" / "worlds"


def load_world(kind: str, seed: int, frames: int, width: int, height: int, cache: Path | None) -> WorldSequence:
    """``make_world`` through an on-disk cache keyed by the renderer's source hash (``cache`` None: no cache)."""
    if cache is None:
        return make_world(kind, seed, frames, width, height)
    path = cache / f"{kind}-s{seed}-n{frames}-{width}x{height}-{_world_version()}.npz"
    if path.exists():
        try:
            z = np.load(path)
            cam = worlds.default_camera(width, height)
            recs = [FrameRecord(keyframe_id=f"{kind}{seed:03d}-{i:04d}", timestamp=0.5 * i, camera=cam,
                                T_world_cam=z["poses"][i].copy(), image=z["images"][i], depth=None,
                                T_world_cam_gt=z["poses"][i].copy(), depth_gt=z["depth"][i], index=i)
                    for i in range(len(z["poses"]))]
            strength = float(z["texture_strength"])
            voxel = float(z["voxel"])
            return WorldSequence(kind, seed, recs, worlds.Scene([], strength), strength, voxel)
        except (OSError, KeyError, ValueError):
            pass  # a broken cache file: render again
    w = make_world(kind, seed, frames, width, height)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
    np.savez(tmp, poses=w.poses, images=np.stack([f.image for f in w.frames]), depth=w.depth_gt,
             texture_strength=w.texture_strength, voxel=w.voxel)
    os.replace(tmp, path)
    return w


# -- one mapped run ---------------------------------------------------------------------------------------------
def _config(resolution: int, switches: dict[str, bool]) -> dict:
    return {"batch_size": BATCH_SIZE, "keyframe_selection": "all", "processing_resolution": resolution,
            "depth_source": "uploaded", **switches}


def _service_outputs(work: Path, fused: bool) -> tuple[list[dict], np.ndarray | None, float]:
    """Reopen the data directory ``map_frames`` left in ``work``: (the stored submap records with their
    diagnostics, the fused global map points (P, 3) or None, seconds the fused map took)."""
    from scarf_service.compose import build_service
    from scarf_service.config import load_settings
    from scarf_service.io.ply import read_ply

    settings = load_settings(data_dir=work / "data", redis_url=None, api_keys=None, api_keys_file=None)
    svc = build_service(settings)
    maps, _ = svc.list_maps(TENANT)
    if not maps:
        return [], None, 0.0
    map_id = maps[0].map_id
    state = svc.repo.get_state(TENANT, map_id)
    records = [state.submaps[s].model_dump() for s in state.submap_order]
    pts = None
    t0 = time.perf_counter()
    if fused:
        key, _ = svc.fused_map(TENANT, map_id)
        pts = read_ply(svc.repo.storage.get_bytes(key))[0].astype(np.float64)
    return records, pts, time.perf_counter() - t0


def frame_diagnostics(records: list[dict], true_scale: np.ndarray, index: dict[str, int]) -> dict:
    """Per-frame scale diagnostics of the done submap ``records`` (dicts with ``keyframe_ids``, ``scale``,
    ``diagnostics.frame_scales``) against the injected ``true_scale`` (N,) of the uploaded frames
    (``index``: keyframe id -> frame). Every (submap, frame) pair counts once (the overlap frame twice)."""
    before, after, uncorrected, n = [], [], 0, 0
    fields, tilts = 0, []
    for r in records:
        if r.get("state") != "done":
            continue
        dc = (r.get("diagnostics") or {}).get("depth_correction") or {}
        if dc.get("applied"):  # frames whose depth correction (engine.depth_correction) was accepted
            acc = np.asarray(dc["accepted"], bool)
            fields += int(acc.sum())
            tilts += np.hypot(*np.asarray(dc["coeffs"], np.float64)[acc][:, :2].T).tolist()
        fs = (r.get("diagnostics") or {}).get("frame_scales")
        if fs is None or len(fs) != len(r["keyframe_ids"]):
            continue
        for kid, f in zip(r["keyframe_ids"], fs, strict=True):
            s = float(true_scale[index[kid]])
            c = float(f) * float(r.get("scale", 1.0))
            before.append(abs(np.log(s)))
            after.append(abs(np.log(s * c)) if c > 0 else float("inf"))
            uncorrected += int(float(f) == 1.0)
            n += 1
    if n == 0:
        return {"frames": 0, "before_mean": None, "before_worst": None, "after_mean": None, "after_worst": None,
                "uncorrected": 0}
    return {"frames": n, "before_mean": float(np.mean(before)), "before_worst": float(np.max(before)),
            "after_mean": float(np.mean(after)), "after_worst": float(np.max(after)), "uncorrected": uncorrected,
            "depth_corrected": fields, "depth_correction_tilt_mean": float(np.mean(tilts)) if tilts else 0.0}


def _metrics(points: np.ndarray, gt_vox: np.ndarray, voxel: float) -> dict:
    m = recon_metrics(points, gt_vox, threshold=THRESHOLD_M, confidence=None, voxel=voxel, gt_voxel=None)
    return {"precision": m.precision, "recall": m.recall, "error": m.error, "n_recon": m.n_recon}


def run_unit(kind: str, seed: int, spec: GenSize, models: tuple[str, ...], rows_for_seed: tuple[str, ...],
             work: Path, cache: Path | None) -> list[dict]:
    """Render (or load) world (kind, seed) and map it with every model × row: a list of run results."""
    t0 = time.perf_counter()
    w = load_world(kind, seed, spec.frames, spec.width, spec.height, cache)
    G, _ = w.gt_surface(stride=2)
    gt_vox = voxel_downsample(G, w.voxel)
    load_s = time.perf_counter() - t0
    index = {f.keyframe_id: i for i, f in enumerate(w.frames)}
    out = []
    for model in models:
        mseed = zlib.crc32(f"{kind}/{model}/{seed}".encode())
        depth, conf, scale, _ = corrupt_batches(w.depth_gt, model, mseed, BATCH_SIZE)
        frames = [dataclasses.replace(f, depth=depth[i], confidence=conf[i]) for i, f in enumerate(w.frames)]
        for row in rows_for_seed:
            rw = work / f"{kind}-{seed}-{model}-{row.replace(' ', '_').replace('/', '')}"
            run = map_frames(frames, rw, _config(spec.resolution, row_switches(row)),
                             name=f"{kind} s{seed} {model} {row}")
            records, fused_pts, fused_s = _service_outputs(rw, row in spec.fused_rows)
            res: dict[str, Any] = {
                "kind": kind, "model": model, "seed": seed, "row": row, "texture_strength": w.texture_strength,
                "frames": len(frames), "submaps": len(run.submaps), "failed_submaps": run.failed,
                "seconds": run.seconds, "load_s": load_s,
                "union": _metrics(run.points, gt_vox, w.voxel) if len(run.points) else
                {"precision": 0.0, "recall": 0.0, "error": float("inf"), "n_recon": 0},
                "fused": _metrics(fused_pts, gt_vox, w.voxel) if fused_pts is not None and len(fused_pts) else None,
                "fused_s": fused_s, "scales": frame_diagnostics(records, scale, index),
                "frame_opt_reasons": sorted({str((r.get("diagnostics") or {}).get("frame_opt")) for r in records}),
            }
            out.append(res)
            u = res["union"]
            _log(f"{kind} s{seed} {model} {row}: P {100 * u['precision']:.1f} E {100 * u['error']:.2f} cm "
                 f"R {100 * u['recall']:.1f}; scale err {res['scales']['after_mean']} ({run.seconds:.1f} s)")
            shutil.rmtree(rw, ignore_errors=True)
    return out


# -- aggregation and tables -------------------------------------------------------------------------------------
def _agg(runs: list[dict], key: str) -> dict | None:
    ms = [r[key] for r in runs if r.get(key) is not None]
    seeds = [r["seed"] for r in runs if r.get(key) is not None]
    if not ms:
        return None
    P = np.array([m["precision"] for m in ms])
    E = np.array([m["error"] for m in ms])
    R = np.array([m["recall"] for m in ms])
    return {"n": len(ms), "precision_mean": float(P.mean()), "precision_worst": float(P.min()),
            "error_mean": float(E.mean()), "error_worst": float(E.max()), "recall_mean": float(R.mean()),
            "recall_worst": float(R.min()), "worst_seed": int(seeds[int(np.argmin(P))])}


def summarize(runs: list[dict]) -> dict:
    """Per kind / model / row: mean and worst seed of union and fused metrics, and the scale diagnostics."""
    out: dict = {}
    keys = sorted({(r["kind"], r["model"], r["row"]) for r in runs})
    for kind, model, row in keys:
        rs = [r for r in runs if (r["kind"], r["model"], r["row"]) == (kind, model, row)]
        sc = [r["scales"] for r in rs if r["scales"]["frames"]]
        scales = None
        if sc:
            scales = {"before_mean": float(np.mean([s["before_mean"] for s in sc])),
                      "before_worst": float(np.max([s["before_worst"] for s in sc])),
                      "after_mean": float(np.mean([s["after_mean"] for s in sc])),
                      "after_worst": float(np.max([s["after_worst"] for s in sc])),
                      "uncorrected": int(sum(s["uncorrected"] for s in sc)),
                      "frames": int(sum(s["frames"] for s in sc))}
        out.setdefault(kind, {}).setdefault(model, {})[row] = {
            "seeds": [r["seed"] for r in rs], "union": _agg(rs, "union"), "fused": _agg(rs, "fused"), "scales": scales,
            "failed_submaps": int(sum(r["failed_submaps"] for r in rs)),
            "seconds_mean": float(np.mean([r["seconds"] for r in rs]))}
    return out


def losses(runs: list[dict], worse: str = "full", better: str = "direct aggregation") -> list[dict]:
    """(kind, model, seed) where ``worse`` has lower union precision than ``better``, largest loss first."""
    by = {(r["kind"], r["model"], r["seed"], r["row"]): r for r in runs}
    out = []
    for (k, m, s, row), r in by.items():
        if row != worse or (k, m, s, better) not in by:
            continue
        d = by[(k, m, s, better)]
        gap = r["union"]["precision"] - d["union"]["precision"]
        if gap < 0:
            out.append({"kind": k, "model": m, "seed": s, "precision_gap": gap,
                        "full_precision": r["union"]["precision"], "direct_precision": d["union"]["precision"],
                        "full_error": r["union"]["error"], "direct_error": d["union"]["error"],
                        "texture_strength": r["texture_strength"]})
    return sorted(out, key=lambda x: x["precision_gap"])


def _mw(a: dict | None, what: str, scale: float = 100.0, digits: int = 1) -> str:
    if a is None:
        return "-"
    return f"{scale * a[what + '_mean']:.{digits}f} / {scale * a[what + '_worst']:.{digits}f}"


def markdown(res: dict) -> str:
    """Tables: full vs direct aggregation (mean / worst seed) per kind and model; fused map; scale
    diagnostics; the ablation rows; the seeds where the full pipeline loses to direct aggregation."""
    S = res["summary"]
    L: list[str] = []
    L += [f"Union of submaps, no extra filter: precision % / error cm / recall % as **mean / worst seed** "
          f"({res['seeds']} seeds, {res['frames']} frames each, 3 cm, voxel 2 cm, 10 cm for open)", "",
          "| kind | model | direct P | full P | direct E | full E | direct R | full R |", "|---" * 8 + "|"]
    for kind, models in S.items():
        for model, rows in models.items():
            d, f = (rows.get("direct aggregation") or {}).get("union"), (rows.get("full") or {}).get("union")
            L.append(f"| {kind} | {model} | {_mw(d, 'precision')} | {_mw(f, 'precision')} | {_mw(d, 'error', 100, 2)} "
                     f"| {_mw(f, 'error', 100, 2)} | {_mw(d, 'recall')} | {_mw(f, 'recall')} |")
    L += ["", "Per kind, over all models (mean of the per-model means; worst = worst single run)", "",
          "| kind | direct P | full P | direct E cm | full E cm | runs where full P < direct P |", "|---" * 6 + "|"]
    lost = res["losses"]
    for kind, models in S.items():
        cells = []
        for row in ("direct aggregation", "full"):
            us = [rows[row]["union"] for rows in models.values() if row in rows and rows[row]["union"]]
            if not us:
                cells += ["-", "-"]
                continue
            cells.append(f"{100 * np.mean([u['precision_mean'] for u in us]):.1f} / "
                         f"{100 * min(u['precision_worst'] for u in us):.1f}")
            cells.append(f"{100 * np.mean([u['error_mean'] for u in us]):.2f} / "
                         f"{100 * max(u['error_worst'] for u in us):.2f}")
        n_pairs = sum(len(rows["full"]["seeds"]) for rows in models.values() if "full" in rows)
        n_lost = sum(1 for x in lost if x["kind"] == kind)
        L.append(f"| {kind} | {cells[0]} | {cells[2]} | {cells[1]} | {cells[3]} | {n_lost} of {n_pairs} |")
    if any((rows.get("full") or {}).get("fused") for models in S.values() for rows in models.values()):
        L += ["", "The service's fused global map (its own confidence filter and voxel grid): precision % / error cm "
              "/ recall %, mean / worst seed", "", "| kind | model | direct P | full P | direct E | full E | direct R "
              "| full R |", "|---" * 8 + "|"]
        for kind, models in S.items():
            for model, rows in models.items():
                d, f = (rows.get("direct aggregation") or {}).get("fused"), (rows.get("full") or {}).get("fused")
                L.append(f"| {kind} | {model} | {_mw(d, 'precision')} | {_mw(f, 'precision')} | "
                         f"{_mw(d, 'error', 100, 2)} | {_mw(f, 'error', 100, 2)} | {_mw(d, 'recall')} | "
                         f"{_mw(f, 'recall')} |")
    L += ["", "Per-frame scale, full pipeline: |log(true scale · frame scale · submap scale)| in % (mean / worst "
          "frame), before = no correction; uncorrected = frame scale exactly 1", "",
          "| kind | model | before | after | uncorrected frames |", "|---" * 5 + "|"]
    for kind, models in S.items():
        for model, rows in models.items():
            sc = (rows.get("full") or {}).get("scales")
            if not sc:
                L.append(f"| {kind} | {model} | - | - | - |")
                continue
            L.append(f"| {kind} | {model} | {100 * sc['before_mean']:.2f} / {100 * sc['before_worst']:.2f} | "
                     f"{100 * sc['after_mean']:.2f} / {100 * sc['after_worst']:.2f} | "
                     f"{sc['uncorrected']} of {sc['frames']} |")
    abl = [r for r in res["rows"] if r not in MAIN_ROWS]
    if abl and res["ablation_seeds"]:
        order = ["direct aggregation", *abl, "full"]
        L += ["", f"Ablation on the first {res['ablation_seeds']} seeds (union): precision % / error cm, mean", "",
              "| kind | model | " + " | ".join(order) + " |", "|---" * (2 + len(order)) + "|"]
        for kind, models in S.items():
            for model in models:
                cells = []
                for row in order:
                    rs = [r for r in res["runs"] if (r["kind"], r["model"], r["row"]) == (kind, model, row)
                          and r["seed"] < res["ablation_seeds"]]
                    cells.append(f"{100 * np.mean([r['union']['precision'] for r in rs]):.1f} / "
                                 f"{100 * np.mean([r['union']['error'] for r in rs]):.2f}" if rs else "-")
                L.append(f"| {kind} | {model} | " + " | ".join(cells) + " |")
    if lost:
        L += ["", f"Runs where the full pipeline is less precise than direct aggregation ({len(lost)}; largest "
              "losses first, at most 15)", "", "| kind | model | seed | texture | direct P / E | full P / E |",
              "|---" * 6 + "|"]
        for x in lost[:15]:
            L.append(f"| {x['kind']} | {x['model']} | {x['seed']} | {x['texture_strength']:.2f} | "
                     f"{100 * x['direct_precision']:.1f} / {100 * x['direct_error']:.2f} | "
                     f"{100 * x['full_precision']:.1f} / {100 * x['full_error']:.2f} |")
    if np.isfinite(res.get("seconds", float("nan"))):
        L += ["", f"{len(res['runs'])} mapped runs, {res['seconds']:.0f} s wall in {res.get('jobs', 1)} process(es) "
              f"({res['cpu_seconds']:.0f} s CPU of this process and its workers), load average "
              f"{res['load_avg'][0]:.1f} at the end; code {res['commit']}."]
    else:
        L += ["", f"{len(res['runs'])} mapped runs, summarized from an interrupted run's records; code "
              f"{res['commit']}."]
    return "\n".join(L) + "\n"


# -- the benchmark ----------------------------------------------------------------------------------------------
def _commit() -> str:
    """The code's commit (``$SCARF_BENCH_COMMIT`` when set, e.g. for an exported tree without .git)."""
    if os.environ.get("SCARF_BENCH_COMMIT"):
        return os.environ["SCARF_BENCH_COMMIT"]
    try:
        here = Path(__file__).resolve().parents[2]
        h = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                           timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "scarf_service"],
                               cwd=here, capture_output=True, text=True, timeout=10).stdout.strip()
        return (h or "unknown") + (" + uncommitted changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _unit_worker(args: tuple) -> list[dict]:
    return run_unit(*args)


def bench_generalization(size: str = "default", out: Path | None = None, *, seeds: int | None = None,
                         kinds: list[str] | None = None, models: list[str] | None = None,
                         rows: list[str] | None = None, ablation_seeds: int | None = None,
                         jobs: int = 2, cache: Path | str | None = "default", work: Path | None = None) -> dict:
    """Run the benchmark of ``size`` (``SIZES``) with the overrides given; write ``generalization.json`` and
    ``generalization.md`` into ``out`` when given. ``jobs`` > 1 maps (kind, seed) units in parallel processes.
    ``cache``: folder of rendered worlds ("default": ``default_cache_dir()``; None: render every time)."""
    spec = SIZES[size]
    kinds_ = tuple(kinds or spec.kinds)
    models_ = tuple(models or spec.models)
    for k in kinds_:
        if k not in KINDS:
            raise ValueError(f"unknown kind {k!r}; expected some of {list(KINDS)}")
    for m in models_:
        if m not in MODELS:
            raise ValueError(f"unknown model {m!r}; expected some of {list(MODELS)}")
    n_seeds = spec.seeds if seeds is None else seeds
    n_abl = min(spec.ablation_seeds if ablation_seeds is None else ablation_seeds, n_seeds)
    if rows:
        try:
            chosen = tuple(dict.fromkeys(_row_name(r.strip()) for r in rows))
        except KeyError as e:
            raise ValueError(f"unknown row {e.args[0]!r}; expected some of {sorted(ROW_ALIASES)}") from None
        main = tuple(r for r in chosen if r in MAIN_ROWS or r.startswith((DC_ROW, SET_ROW, DN_ROW)))
        abl = tuple(r for r in chosen if r not in main)
        if not main:  # only ablation rows asked for: run them on every seed
            main, abl, n_abl = abl, (), 0
    else:
        main, abl = spec.rows, spec.ablation_rows if n_abl else ()
    cache_dir = default_cache_dir() if cache == "default" else (Path(cache) if cache else None)
    shm = Path("/dev/shm")  # the service fsyncs every upload: a RAM disk keeps that out of the measurement
    tmp = tempfile.TemporaryDirectory(prefix="scarf-bench-gen-", dir=shm if shm.is_dir() and os.access(shm, os.W_OK)
                                      else None) if work is None else None
    root = Path(tmp.name) if tmp else Path(work)  # type: ignore[arg-type]
    t0, c0 = time.perf_counter(), time.process_time()
    # the main rows of every seed first, the ablation rows after: an interrupted run has whole seeds
    units = [(kind, seed, spec, models_, main, root, cache_dir) for seed in range(n_seeds) for kind in kinds_]
    units += [(kind, seed, spec, models_, abl, root, cache_dir) for seed in range(n_abl) for kind in kinds_ if abl]
    runs: list[dict] = []
    partial = Path(out) / "generalization.partial.jsonl" if out is not None else None
    if partial is not None:
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.write_text("")

    def _keep(rs: list[dict]) -> None:
        runs.extend(rs)
        if partial is not None:  # progress on disk: an interrupted run can still be summarized (--from-runs)
            with partial.open("a") as fh:
                for r in rs:
                    fh.write(json.dumps(r, default=float) + "\n")

    try:
        if jobs > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=jobs) as ex:
                for r in ex.map(_unit_worker, units):
                    _keep(r)
        else:
            for u in units:
                _keep(run_unit(*u))
    finally:
        if tmp:
            tmp.cleanup()
    c_children = os.times().children_user + os.times().children_system
    res = {"size": size, "frames": spec.frames, "seeds": n_seeds, "ablation_seeds": n_abl if abl else 0,
           "kinds": list(kinds_), "models": list(models_), "rows": [*main, *abl], "batch_size": BATCH_SIZE,
           "resolution": spec.resolution, "image": [spec.width, spec.height], "threshold": THRESHOLD_M,
           "jobs": jobs, "runs": runs, "seconds": time.perf_counter() - t0,
           "cpu_seconds": time.process_time() - c0 + c_children}
    res = finish(res)
    if out is not None:
        write(res, Path(out))
        if partial is not None:
            partial.unlink(missing_ok=True)
    return res


def finish(res: dict) -> dict:
    """Add the summary, the losses, load, commit and date to a results dict with ``runs``."""
    runs = res["runs"]
    return {**res, "summary": summarize(runs), "losses": losses(runs), "load_avg": list(os.getloadavg()),
            "commit": res.get("commit") or _commit(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def write(res: dict, out: Path) -> None:
    """``generalization.json`` and ``generalization.md`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "generalization.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
    (out / "generalization.md").write_text(markdown(res))


def from_runs(path: Path, out: Path) -> dict:
    """Summarize the runs of an interrupted benchmark (``generalization.partial.jsonl``) into ``out``."""
    runs = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    per_kind = [len({r["seed"] for r in runs if r["kind"] == k}) for k in dict.fromkeys(r["kind"] for r in runs)]
    seeds = f"{min(per_kind)}-{max(per_kind)}" if min(per_kind) != max(per_kind) else per_kind[0]
    abl_seeds = sorted({r["seed"] for r in runs if r["row"] not in MAIN_ROWS})
    rows = list(dict.fromkeys(r["row"] for r in runs))
    res = finish({"size": "partial", "frames": max(r["frames"] for r in runs), "seeds": seeds,
                  "ablation_seeds": len(abl_seeds), "kinds": list(dict.fromkeys(r["kind"] for r in runs)),
                  "models": list(dict.fromkeys(r["model"] for r in runs)), "rows": rows, "batch_size": BATCH_SIZE,
                  "threshold": THRESHOLD_M, "runs": runs, "seconds": float("nan"), "cpu_seconds": float("nan")})
    write(res, out)
    return res




def run_from_args(args: argparse.Namespace) -> dict:
    """Run with parsed arguments (``size``, ``out`` and the options of ``add_arguments``)."""
    def _list(v: str | None) -> list[str] | None:
        return [x.strip() for x in v.split(",") if x.strip()] if v else None

    g = vars(args).get
    return bench_generalization(args.size, Path(args.out), seeds=g("seeds"), kinds=_list(g("kinds")),
                                models=_list(g("models")), rows=_list(g("rows")), ablation_seeds=g("ablation_seeds"),
                                jobs=g("jobs") or 2, cache=None if g("no_cache") else "default")


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
    p = argparse.ArgumentParser(prog="python -m scarf_service.bench.generalization", description=GENERALIZATION_HELP)
    p.add_argument("--size", choices=list(SIZES), default="default")
    p.add_argument("--out", default="docs/bench", help="folder for generalization.json and generalization.md")
    add_generalization_arguments(p)
    p.add_argument("--from-runs", help="summarize an interrupted run's generalization.partial.jsonl into --out")
    args = p.parse_args(argv)
    res = from_runs(Path(args.from_runs), Path(args.out)) if args.from_runs else run_from_args(args)
    sys.stdout.write(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
