"""The engine owner's development loop for issue 12 (not the held-out benchmark: see bench.generalization).

Maps the project's own synthetic room / corridor and 7-Scenes through the service's job code
(``bench.quality.map_frames``, GT poses, every frame a keyframe, batch 6, processing resolution 252) with four
depth-error models applied per batch, and prints precision / error (cm) / recall of the union of the submaps
(raw: no filter of the evaluator; "filt": with the paper's 25th-percentile filter on the points), and the
per-frame scale error |log(true scale x frame scale x submap scale)| before and after, with the frames whose
scale stayed exactly 1 ("unsolved"). Rows: direct, nosub (w/o submap opt), noframe, nofus, full, and oracle
(each frame's depth divided by its true median scale, then direct aggregation with fusion: what a perfect
scale estimate would give). Models: gfm (``sim.gfm``), uninf (gfm depth, confidence uniform random), tilt
(scale 3 %, a tilt of N(0, 3 %) across the image, 0.5 % noise, flying pixels with low confidence, confidence
U(0.9, 1) elsewhere), affine (scale 4 %, shift 3 cm, 1.5 % warp, holes, partly informative confidence).

Usage: ``.venv/bin/python docs/bench/dev_ablation.py --scenes room,7scenes --models gfm,uninf,tilt,affine
--seeds 1 --frames 21 --rows direct,nosub,full [--extra JSON]`` (JSON: map-config overrides).
"""
from __future__ import annotations
import dataclasses, json, sys, time, argparse
from pathlib import Path
import numpy as np
from scarf_service.bench.quality import load_scene, SceneSpec, _synthetic, SEVEN_SCENES_DIR, map_frames, batch_starts
from scarf_service.eval.recon import recon_metrics, confidence_mask
from scarf_service.sim.gfm import simulate_gfm_depth
from scipy import ndimage

def model_gfm(D, rng, B):
    return simulate_gfm_depth(D, seed=int(rng.integers(1 << 30)), batch_size=B)

def model_uninf(D, rng, B):
    d, c = simulate_gfm_depth(D, seed=int(rng.integers(1 << 30)), batch_size=B)
    c = np.where(d > 0, rng.uniform(0.01, 1, d.shape), 0).astype(np.float32)
    return d, c

def model_tilt(D, rng, B):
    n, h, w = D.shape
    s = np.exp(rng.normal(0, 0.03, n))
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    u = u / w - 0.5; v = v / h - 0.5
    a = rng.normal(0, 0.03, (n, 2))
    tilt = 1 + a[:, 0, None, None] * u + a[:, 1, None, None] * v
    d = D * s[:, None, None] * tilt * (1 + 0.005 * rng.standard_normal(D.shape))
    # flying pixels at edges
    lo = ndimage.minimum_filter(np.where(D > 0, D, 1e9), size=(1, 3, 3))
    hi = ndimage.maximum_filter(D, size=(1, 3, 3))
    edge = (hi / np.maximum(lo, 1e-6) > 1.1) & (D > 0)
    mix = rng.uniform(0, 1, D.shape)
    d = np.where(edge, lo * mix + hi * (1 - mix), d)
    c = np.where(D > 0, rng.uniform(0.9, 1.0, D.shape), 0)
    c = np.where(edge, rng.uniform(0.1, 0.5, D.shape), c)
    return d.astype(np.float32), c.astype(np.float32)

def model_affine(D, rng, B):
    n, h, w = D.shape
    s = np.exp(rng.normal(0, 0.04, n)); b = rng.normal(0, 0.03, n)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    warp = np.zeros_like(D)
    for k in range(n):
        f = rng.uniform(-1.2, 1.2, (3, 2)); ph = rng.uniform(0, 6.28, 3)
        warp[k] = sum(np.cos(2*np.pi*(f[q,0]*u/w + f[q,1]*v/h) + ph[q]) for q in range(3))
    warp = 0.015 * warp / np.sqrt((warp**2).mean(axis=(1, 2), keepdims=True))
    d = (D * s[:, None, None] + b[:, None, None]) * (1 + warp) * (1 + 0.01 * rng.standard_normal(D.shape))
    holes = ndimage.gaussian_filter(rng.standard_normal(D.shape), (0, 8, 8)) > 0.12
    d = np.where(holes | (D <= 0), 0, d)
    err = np.abs(warp)
    c = np.where(d > 0, np.exp(-err / 0.015) * rng.uniform(0.7, 1.0, D.shape), 0)
    return d.astype(np.float32), c.astype(np.float32)

MODELS = {"gfm": model_gfm, "uninf": model_uninf, "tilt": model_tilt, "affine": model_affine}

def corrupt(frames, B, model, seed):
    rng = np.random.default_rng(seed)
    D = np.stack([f.depth_gt for f in frames])
    out = [None] * len(frames)
    for k, s in enumerate(batch_starts(len(frames), B)):
        idx = list(range(s, min(s + B, len(frames))))
        d, c = MODELS[model](D[idx], rng, B)
        for j, i in enumerate(idx):
            if out[i] is None:
                out[i] = (d[j], c[j])
    return [dataclasses.replace(f, depth=o[0], confidence=o[1]) for f, o in zip(frames, out)]

ROWS = {"direct": {"frame_scale_opt": False, "submap_scale_opt": False, "point_fusion": False},
        "nosub": {"submap_scale_opt": False}, "noframe": {"frame_scale_opt": False},
        "nofus": {"point_fusion": False}, "full": {},
        "oracle": {"frame_scale_opt": False, "submap_scale_opt": False}}

def oracle_frames(frames):
    out = []
    for f in frames:
        m = (f.depth > 0) & (f.depth_gt > 0)
        t = float(np.median(np.log(f.depth[m] / f.depth_gt[m])))
        out.append(dataclasses.replace(f, depth=(f.depth * np.exp(-t)).astype(np.float32)))
    return out

def frame_errors(run, frames):
    idx = {f.keyframe_id: k for k, f in enumerate(frames)}
    true = {}
    for f in frames:
        m = (f.depth > 0) & (f.depth_gt > 0)
        true[f.keyframe_id] = float(np.median(np.log(f.depth[m] / f.depth_gt[m])))
    before, after, unsolved = [], [], 0
    for s in run.submaps:
        fs = (s.get("diagnostics") or {}).get("frame_scales") or [1.0] * len(s["keyframe_ids"])
        for kf, v in zip(s["keyframe_ids"], fs):
            before.append(abs(true[kf])); after.append(abs(true[kf] + np.log(v) + np.log(s["scale"])))
            unsolved += v == 1.0
    return float(np.mean(before)), float(np.mean(after)), float(np.max(after)), unsolved, len(after)

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default="room,corridor,7scenes")
    ap.add_argument("--models", default="gfm,uninf,tilt")
    ap.add_argument("--rows", default="direct,nosub,full")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=26)
    ap.add_argument("--B", type=int, default=6)
    ap.add_argument("--extra", default="{}")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    specs = {"room": _synthetic("room", 45, a.frames), "corridor": _synthetic("corridor", 232, a.frames),
             "open": _synthetic("open", 374, a.frames, voxel=0.1),
             "7scenes": SceneSpec("7scenes", f"{SEVEN_SCENES_DIR}?stride=7", a.frames, gt_stride=4, real=True),
             "7dense": SceneSpec("7dense", f"{SEVEN_SCENES_DIR}?stride=2", a.frames, gt_stride=4, real=True)}
    extra = json.loads(a.extra)
    results = []
    import os; work = Path(f"/tmp/dev/work-{os.getpid()}"); k = 0
    for sn in a.scenes.split(","):
        scene = load_scene(specs[sn]); gt = scene.gt_voxelized(); v = scene.spec.voxel
        for model in a.models.split(","):
            for seed in range(a.seeds):
                fr = corrupt(scene.frames, a.B, model, 1000 * seed + 7)
                for row in a.rows.split(","):
                    k += 1
                    cfg = {"batch_size": a.B, "keyframe_selection": "all", "processing_resolution": 252,
                           "depth_source": "uploaded", **ROWS[row], **extra}
                    import shutil; shutil.rmtree(work, ignore_errors=True)
                    run = map_frames(oracle_frames(fr) if row == "oracle" else fr, work / f"r{k}", cfg)
                    raw = recon_metrics(run.points, gt, threshold=0.03, confidence=None, voxel=v, gt_voxel=None)
                    flt = recon_metrics(run.points, gt, threshold=0.03, confidence=run.confidence, voxel=v, gt_voxel=None)
                    fb, fa, fw, uns, nf = frame_errors(run, fr)
                    r = dict(scene=sn, model=model, seed=seed, row=row, P=raw.precision, E=raw.error * 100, R=raw.recall,
                             Pf=flt.precision, Ef=flt.error * 100, Rf=flt.recall, fe_before=fb * 100, fe_after=fa * 100,
                             fe_worst=fw * 100, unsolved=uns, nframes=nf, sec=run.seconds)
                    results.append(r)
                    print(f"{sn:9s} {model:7s} s{seed} {row:7s} P {raw.precision:.3f} E {raw.error*100:5.2f} R {raw.recall:.3f} | "
                          f"filt P {flt.precision:.3f} E {flt.error*100:5.2f} R {flt.recall:.3f} | frame err {fb*100:.2f}->{fa*100:.2f}% "
                          f"(worst {fw*100:.2f}) unsolved {uns}/{nf} {run.seconds:.1f}s", flush=True)
    # summary
    print("\nsummary (mean / worst P, mean E) raw | filtered")
    import itertools
    keys = sorted({(r["scene"], r["model"], r["row"]) for r in results})
    for key in keys:
        rs = [r for r in results if (r["scene"], r["model"], r["row"]) == key]
        P = [r["P"] for r in rs]; E = [r["E"] for r in rs]; Pf = [r["Pf"] for r in rs]; Ef = [r["Ef"] for r in rs]
        print(f"{key[0]:9s} {key[1]:7s} {key[2]:7s} P {np.mean(P):.3f}/{np.min(P):.3f} E {np.mean(E):.2f}/{np.max(E):.2f} | "
              f"Pf {np.mean(Pf):.3f}/{np.min(Pf):.3f} Ef {np.mean(Ef):.2f} | fe {np.mean([r['fe_after'] for r in rs]):.2f}%")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))

if __name__ == "__main__":
    main()
