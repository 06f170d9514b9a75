"""Per-submap and per-frame diagnosis of one held-out run (issue 12, the worst seeds): maps (kind, seed, model) of
``bench.generalization`` through the service (full row unless ``--row``), then prints per submap its scale, the
frame-opt reason / gain, the depth-correction reasons, the filter's cut and the precision / error of its points
(3 cm, against the exact surface of the whole sequence), and per frame the true scale s, the solved frame scale f,
the effective error log(s f S) (S the submap scale), the matches, whether frame opt solved it and whether a depth
correction was accepted, and the frame's final depth against the exact depth at the processing grid: the share of
pixels within 3 cm, the median and the plane fit ``log(d / D) ~ c + a x + b y`` (scale / tilt, %).

    .venv/bin/python docs/bench/worst_seeds.py flat 2 gfm_tilt [--row direct] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import zlib
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from scarf_service.bench.generalization import (
    BATCH_SIZE,
    THRESHOLD_M,
    _config,
    _row_name,
    default_cache_dir,
    load_world,
    row_switches,
)
from scarf_service.bench.quality import TENANT, map_frames
from scarf_service.engine.resize import resize_depth
from scarf_service.eval.recon import voxel_downsample
from scarf_service.sim.depth_errors import corrupt_batches


def _plane(d: np.ndarray, D: np.ndarray) -> tuple[float, float, float, float] | None:
    """(share within 3 cm, median log(d/D), c, hypot(a, b)) of frame depth d against exact D (same grid)."""
    h, w = d.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - (w - 1) / 2) / (w / 2), (v - (h - 1) / 2) / (h / 2)
    ok = (d > 0) & (D > 0)
    if ok.sum() < 100:
        return None
    e = np.log(d[ok] / D[ok])
    within = float(np.mean(np.abs(d[ok] - D[ok]) < THRESHOLD_M))
    m = np.abs(e - np.median(e)) < 0.15
    A = np.stack([np.ones(m.sum()), x[ok][m], y[ok][m]], 1)
    coef, *_ = np.linalg.lstsq(A, e[m], rcond=None)
    return within, float(np.median(e)), float(coef[0]), float(np.hypot(coef[1], coef[2]))


def diagnose(kind: str, seed: int, model: str, row: str = "full", work: Path | None = None) -> dict:
    """Map one run and collect the per-submap / per-frame diagnostics (see the module docstring)."""
    from scarf_service.compose import build_service
    from scarf_service.config import load_settings
    from scarf_service.jobs.submaps import get_submap

    w = load_world(kind, seed, 21, 320, 240, default_cache_dir())
    G, _ = w.gt_surface(stride=2)
    gt_vox = voxel_downsample(G, w.voxel)
    tree = cKDTree(gt_vox)
    mseed = zlib.crc32(f"{kind}/{model}/{seed}".encode())
    depth, conf, scale, src = corrupt_batches(w.depth_gt, model, mseed, BATCH_SIZE)
    frames = [dataclasses.replace(f, depth=depth[i], confidence=conf[i]) for i, f in enumerate(w.frames)]
    index = {f.keyframe_id: i for i, f in enumerate(w.frames)}
    tmp = Path(tempfile.mkdtemp(dir=work))
    try:
        run = map_frames(frames, tmp, _config(252, row_switches(_row_name(row))), name=f"{kind} {seed} {model}")
        settings = load_settings(data_dir=tmp / "data", redis_url=None, api_keys=None, api_keys_file=None)
        svc = build_service(settings)
        map_id = svc.list_maps(TENANT)[0][0].map_id
        state = svc.repo.get_state(TENANT, map_id)
        recs = [state.submaps[s].model_dump() for s in state.submap_order]
        subs = []
        voxel_dist = None
        if len(run.points):
            vox = voxel_downsample(run.points, w.voxel)
            voxel_dist = tree.query(vox)[0]
        for r in recs:
            sm = get_submap(svc.repo, TENANT, map_id, r["submap_id"])
            a = index[r["anchor_keyframe_id"]]
            p = run.points[run.frame_index == a]
            dist = tree.query(voxel_downsample(p, w.voxel))[0] if len(p) else np.zeros(0)
            dg = r.get("diagnostics") or {}
            dc = dg.get("depth_correction") or {}
            fo = dg.get("frame_opt")
            S = float(r.get("scale", 1.0))
            per_frame = []
            for k, kid in enumerate(r["keyframe_ids"]):
                i = index[kid]
                size = (sm.depth.shape[2], sm.depth.shape[1])
                D = resize_depth(w.depth_gt[i], size)
                fin = _plane(sm.depth[k].astype(np.float64) * S, D)
                raw = _plane(resize_depth(depth[i], size).astype(np.float64), D)
                f = float(sm.frame_scales[k])
                per_frame.append({
                    "frame": i, "batch": src[i], "true_scale": float(scale[i]), "frame_scale": f,
                    "eff_err": float(np.log(scale[i] * f * S)),
                    "solved": (dg.get("frames_solved") or [None] * 6)[k],
                    "sparse": ((dg.get("frame_matches") or {}).get("sparse") or [0] * 6)[k],
                    "dense": ((dg.get("frame_matches") or {}).get("dense") or [0] * 6)[k],
                    "dc_accepted": (dc.get("accepted") or [None] * 6)[k] if dc else None,
                    "final": fin, "raw": raw})
            subs.append({
                "submap": r["submap_id"], "anchor": a, "scale": S, "frame_opt": fo, "gain": dg.get("frame_opt_gain"),
                "dc_reason": dc.get("reason"), "dc_applied": dc.get("applied"),
                "dc_common": (dc.get("common") or {}).get("reason") if dc else None,
                "cut": dg.get("confidence_cut_share"), "d_max": dg.get("d_max"),
                "fused_fraction": dg.get("fused_fraction"), "n_points": len(p),
                "cpu_seconds": dg.get("cpu_seconds"), "frame_resolve": dg.get("frame_resolve"),
                "common_pinned": dg.get("common_pinned"),
                "precision": float(np.mean(dist < THRESHOLD_M)) if len(dist) else None,
                "error": float(np.mean(dist)) if len(dist) else None, "frames": per_frame})
        out = {"kind": kind, "seed": seed, "model": model, "row": row, "texture": w.texture_strength,
               "precision": float(np.mean(voxel_dist < THRESHOLD_M)) if voxel_dist is not None else None,
               "error": float(np.mean(voxel_dist)) if voxel_dist is not None else None, "submaps": subs}
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _pct(x: float | None, d: int = 1) -> str:
    return "-" if x is None else f"{100 * x:.{d}f}"


def print_report(res: dict) -> None:
    """The diagnostics of ``diagnose`` as text."""
    print(f"## {res['kind']} seed {res['seed']} {res['model']} {res['row']}: texture {res['texture']:.2f}, union "
          f"P {_pct(res['precision'])} % E {_pct(res['error'], 2)} cm")
    for s in res["submaps"]:
        print(f"- {s['submap']} (anchor {s['anchor']}): S {s['scale']:.4f}, P {_pct(s['precision'])} E "
              f"{_pct(s['error'], 2)} ({s['n_points']} pts); frame opt: {s['frame_opt']} gain {s['gain']}; dc: "
              f"{s['dc_reason']} applied {s['dc_applied']} common {s['dc_common']}; cut {s['cut']} d_max {s['d_max']}")
        fr = s.get("frame_resolve") or {}
        print(f"    held common: {s.get('common_pinned')}; resolve: applied {fr.get('applied')} gain {fr.get('gain')}; "
              f"cpu {s.get('cpu_seconds')}")
        for f in s["frames"]:
            fin, raw = f["final"], f["raw"]
            fs = "-" if fin is None else (f"within3cm {_pct(fin[0])} med {_pct(fin[1], 2)} c {_pct(fin[2], 2)} "
                                          f"tilt {_pct(fin[3], 2)}")
            rs = "-" if raw is None else f"raw within {_pct(raw[0])} tilt {_pct(raw[3], 2)}"
            print(f"    f{f['frame']:2d} b{f['batch']} s {f['true_scale']:.4f} f {f['frame_scale']:.4f} err "
                  f"{_pct(f['eff_err'], 2)} % solved {f['solved']} sp {f['sparse']} de {f['dense']} dc "
                  f"{f['dc_accepted']} | {fs} | {rs}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("kind")
    p.add_argument("seed", type=int)
    p.add_argument("model")
    p.add_argument("--row", default="full")
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    res = diagnose(a.kind, a.seed, a.model, a.row)
    print_report(res)
    if a.json:
        a.json.write_text(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":
    main()
