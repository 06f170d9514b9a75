"""Per-frame scale / tilt / warp error of the engine's depth, before and after ``engine.depth_correction``
(issue 12), on the held-out worlds (``bench.worlds``) and error models (``sim.depth_errors``) plus hostile ones of
this script's own. Each batch of 6 frames goes through ``engine.pipeline.build_submap`` (true poses, uploaded
depth, 252 px, SIFT) once per mode; per frame the final depth is compared with the exact depth at the processing
resolution: ``log(d / D) ~ c + a x + b y`` (least squares over the pixels within 15 %), reported as |c| (scale
error), hypot(a, b) (tilt error) and the RMS of what the plane leaves (warp), all in %. Ground truth is used for
the score only.

    .venv/bin/python docs/bench/depth_correction_dev.py --kinds room,flat --models gfm_tilt,radial --seeds 2 \
        --modes off,tilt
"""

from __future__ import annotations

import argparse
import time
import zlib

import numpy as np

from scarf_service.bench.generalization import default_cache_dir, load_world
from scarf_service.engine.config import MapConfig
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap
from scarf_service.engine.resize import processing_size, resize_depth
from scarf_service.engine.types import Frame
from scarf_service.sim import depth_errors as de


def _coords(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return (u - (w - 1) / 2) / (w / 2), (v - (h - 1) / 2) / (h / 2)


def radial(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Hostile: per-frame scale (3 %) and a radial warp d = s D (1 + k (r^2 - 2/3)), k ~ N(0, 3 %) per frame,
    0.5 % noise, confidence U(0.9, 1)."""
    g = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    D = np.asarray(depth_gt, np.float64)
    n, h, w = D.shape
    s = np.exp(g.normal(0, 0.03, n))
    k = g.normal(0, 0.03, n)
    x, y = _coords(h, w)
    d = s[:, None, None] * D * (1 + k[:, None, None] * (x * x + y * y - 2 / 3)) * (1 + 0.005 * g.normal(size=D.shape))
    c = g.uniform(0.9, 1.0, D.shape)
    d, c = de._finish(d, c, D)
    return d, c, {"scale": s, "k": k}


def common_radial(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Hostile: the SAME radial warp (k = 4 %) in every frame (a lens-like bias no transfer can see), scale 3 %,
    0.5 % noise."""
    g = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    D = np.asarray(depth_gt, np.float64)
    n, h, w = D.shape
    s = np.exp(g.normal(0, 0.03, n))
    x, y = _coords(h, w)
    d = s[:, None, None] * D * (1 + 0.04 * (x * x + y * y - 2 / 3)) * (1 + 0.005 * g.normal(size=D.shape))
    d, c = de._finish(d, g.uniform(0.9, 1.0, D.shape), D)
    return d, c, {"scale": s}


def exact(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, dict]:
    """No error at all: the stage must do nothing."""
    D = np.asarray(depth_gt, np.float64)
    d, c = de._finish(D.copy(), np.ones(D.shape), D)
    return d, c, {"scale": np.ones(len(D))}


def scale_only(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Per-frame scale (3 %) and 0.5 % noise, no tilt: nothing for the stage to do beyond the frame scales."""
    g = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    D = np.asarray(depth_gt, np.float64)
    s = np.exp(g.normal(0, 0.03, len(D)))
    d = s[:, None, None] * D * (1 + 0.005 * g.normal(size=D.shape))
    d, c = de._finish(d, g.uniform(0.9, 1.0, D.shape), D)
    return d, c, {"scale": s}


VERBOSE = False
EXTRA = {"radial": radial, "common_radial": common_radial, "exact": exact, "scale_only": scale_only}
de.MODELS.update({k: v for k, v in EXTRA.items() if k not in de.MODELS})


def frame_errors(d: np.ndarray, D: np.ndarray) -> tuple[float, float, float] | None:
    """(|c|, hypot(a, b), RMS of the rest) of log(d / D) over the pixels within 15 % -> fractions."""
    h, w = d.shape
    x, y = _coords(h, w)
    ok = (d > 0) & (D > 0)
    if ok.sum() < 200:
        return None
    e = np.log(d[ok] / D[ok])
    m = np.abs(e - np.median(e)) < 0.15
    A = np.stack([np.ones(m.sum()), x[ok][m], y[ok][m]], 1)
    coef, *_ = np.linalg.lstsq(A, e[m], rcond=None)
    rest = e[m] - A @ coef
    return abs(coef[0]), float(np.hypot(coef[1], coef[2])), float(np.sqrt(np.mean(rest ** 2)))


def corrupted_frames(kind: str, seed: int, model: str, res: int) -> tuple[list[Frame], list[np.ndarray]]:
    """The held-out world ``kind``/``seed`` (21 frames) with ``model``'s depth, as the benchmark seeds it: its frames
    and the exact depth at the processing grid of ``res`` (metres)."""
    w = load_world(kind, seed, 21, 320, 240, default_cache_dir())
    mseed = zlib.crc32(f"{kind}/{model}/{seed}".encode())
    depth, conf, _, _ = de.corrupt_batches(w.depth_gt, model, mseed, 6)
    frames = [Frame(f.keyframe_id, f.timestamp, f.image, f.camera.K, f.T_world_cam, depth[i], conf[i])
              for i, f in enumerate(w.frames)]
    H0, W0 = w.frames[0].image.shape[:2]
    size = processing_size(W0, H0, res)
    return frames, [resize_depth(D, size) for D in w.depth_gt]


def run(kind: str, seed: int, model: str, modes: list[str], res: int = 252) -> dict:
    frames, gt = corrupted_frames(kind, seed, model, res)
    out: dict = {}
    matcher = SiftMatcher()
    for mode in modes:
        cfg = MapConfig(batch_size=6, keyframe_selection="all", processing_resolution=res, depth_source="uploaded",
                        depth_correction=mode)
        errs, acc, secs, n = [], 0, [], 0
        raw = []
        for s0 in de.batch_starts(len(frames)):
            idx = list(range(s0, min(s0 + 6, len(frames))))
            sm = build_submap(f"s{s0}", [frames[i] for i in idx], cfg, None, matcher, d_max=None,
                              prediction=_pred([frames[i] for i in idx], res))
            dc = sm.diagnostics.get("depth_correction") or {}
            acc += int(np.sum(dc.get("accepted") or [0]))
            secs.append(sm.timings.get("depth_correction", 0.0))
            sub_e = []
            for k, i in enumerate(idx):
                e = frame_errors(sm.depth[k], gt[i])
                sub_e.append(e)
                r = frame_errors(resize_depth(np.asarray(frames[i].depth), gt[i].shape[::-1]), gt[i])
                n += 1
                if e is not None:
                    errs.append(e)
                if r is not None:
                    raw.append(r)
            if VERBOSE and dc:
                te = [x[1] for x in sub_e if x is not None]
                print(f"<!-- {kind} {model} s{seed} {mode} submap {s0}: held-out {dc.get('residual_before'):.4f} -> "
                      f"{dc.get('residual_after'):.4f} accepted {sum(dc.get('accepted'))} gain "
                      f"{np.round(dc.get('per_frame_gain') or [], 2).tolist()} tilt err {100 * np.mean(te):.2f} "
                      f"sigma {dc.get('sigma')} -->")
                cm = dc.get("common")
                if cm:
                    print(f"<!--   common: {cm.get('reason')} theta {np.round(cm.get('theta') or [], 4).tolist()} std "
                          f"{np.round(cm.get('std') or [], 4).tolist()} gain {cm.get('gain')} ends {cm.get('ends')} "
                          f"px {cm.get('pixel_sigma')} -->")
        E, R = np.array(errs), np.array(raw)
        out[mode] = {"scale": float(E[:, 0].mean()), "scale_worst": float(E[:, 0].max()),
                     "tilt": float(E[:, 1].mean()), "tilt_worst": float(E[:, 1].max()), "warp": float(E[:, 2].mean()),
                     "accepted": acc, "frames": n,
                     "seconds": float(np.mean(secs)), "raw_tilt": float(R[:, 1].mean()),
                     "raw_scale": float(R[:, 0].mean())}
    return out


def _pred(frames: list[Frame], res: int):  # the uploaded depth backend, as the service runs it
    from scarf_service.engine.depth.uploaded import UploadedDepth
    from scarf_service.engine.pipeline import predict_depth, prepare_batch

    return predict_depth(prepare_batch(frames, res), UploadedDepth())


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--kinds", default="room")
    p.add_argument("--models", default="gfm_tilt")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--modes", default="off,tilt")
    p.add_argument("--verbose", action="store_true")
    a = p.parse_args()
    global VERBOSE
    VERBOSE = a.verbose
    modes = a.modes.split(",")
    print("| kind | model | seed | mode | scale err % mean / worst | tilt err % mean / worst | warp rms % | "
          "accepted | ms |")
    print("|---" * 9 + "|")
    for kind in a.kinds.split(","):
        for model in a.models.split(","):
            for seed in range(a.seeds):
                t0 = time.perf_counter()
                r = run(kind, seed, model, modes)
                for mode in modes:
                    x = r[mode]
                    print(f"| {kind} | {model} | {seed} | {mode} | {100 * x['scale']:.2f} / "
                          f"{100 * x['scale_worst']:.2f} | {100 * x['tilt']:.2f} / {100 * x['tilt_worst']:.2f} | "
                          f"{100 * x['warp']:.2f} | "
                          f"{x['accepted']} of {x['frames']} | {1000 * x['seconds']:.0f} |", flush=True)
                raw = r[modes[0]]
                print(f"<!-- raw input: scale {100 * raw['raw_scale']:.2f} tilt {100 * raw['raw_tilt']:.2f}"
                      f" ({time.perf_counter() - t0:.0f} s) -->", flush=True)


if __name__ == "__main__":
    main()
