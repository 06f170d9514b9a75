"""Per-frame affine error (scale, shift) and what is left of the engine's depth, before and after
``engine.depth_correction`` (issue 12, the ``affine_warp`` model and its components of ``affine_components.py``).
Each batch of 6 frames goes through ``engine.pipeline.build_submap`` (true poses, uploaded depth, 252 px, SIFT) once
per mode, as ``depth_correction_dev.py`` does; per frame the final depth d is compared with the exact depth D at the
processing resolution: the robust least-squares fit ``d ~ (1 + a) D + b`` over the pixels within 15 % gives the
scale error |a| and the shift error |b| / median(D) (%), the RMS of what the affine fit leaves (%, the warp), and
the share of pixels with |d - D| < 3 cm (a per-frame proxy of the map's precision). Ground truth only scores.

    .venv/bin/python docs/bench/affine_dev.py --kinds room,rotation --models affine_warp,aw_shift --seeds 2 \
        --modes off,tilt_metric [--verbose]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import affine_components  # noqa: F401  (registers the variants and the hostile models)
from depth_correction_dev import _pred, corrupted_frames

import scarf_service.engine.pipeline as pipeline
from scarf_service.engine.config import MapConfig
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap
from scarf_service.engine.resize import resize_depth
from scarf_service.sim import depth_errors as de

CAPTURE: list[dict] = []
"""With ``--capture OUT.pkl``: every submap's inputs to the depth-correction stage and its exact depth."""
_CURRENT: dict = {}
_orig_fit = pipeline.fit_depth_correction


def _spy(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T: np.ndarray, mode: str, **kw: object) -> object:
    if _CURRENT.get("on"):
        CAPTURE.append({"depth": np.array(depth), "valid": np.array(valid), "K": np.array(K), "T": np.array(T),
                        "mode": mode, "matches": list(kw.get("matches") or []),  # type: ignore[call-overload]
                        "gt": np.array(_CURRENT["gt"]), "tag": _CURRENT["tag"]})
    return _orig_fit(depth, valid, K, T, mode, **kw)  # type: ignore[arg-type]


pipeline.fit_depth_correction = _spy  # type: ignore[assignment]


def affine_errors(d: np.ndarray, D: np.ndarray) -> tuple[float, float, float, float] | None:
    """(|a|, |b| / median D, RMS of the rest relative to D, share |d - D| < 3 cm) of ``d ~ (1 + a) D + b``."""
    ok = (d > 0) & (D > 0)
    if ok.sum() < 200:
        return None
    x, y = D[ok].astype(np.float64), d[ok].astype(np.float64)
    m = np.abs(np.log(y / x) - np.median(np.log(y / x))) < 0.15
    A = np.stack([x[m], np.ones(m.sum())], 1)
    coef, *_ = np.linalg.lstsq(A / x[m, None], y[m] / x[m], rcond=None)
    med = float(np.median(x))
    rest = (y[m] - A @ coef) / x[m]
    return (abs(coef[0] - 1.0), abs(coef[1]) / med, float(np.sqrt(np.mean(rest ** 2))),
            float(np.mean(np.abs(y - x) < 0.03)))


def run(kind: str, seed: int, model: str, modes: list[str], res: int = 252, verbose: bool = False) -> dict:
    frames, gt = corrupted_frames(kind, seed, model, res)
    out: dict = {}
    matcher = SiftMatcher()
    for mode in modes:
        cfg = MapConfig(batch_size=6, keyframe_selection="all", processing_resolution=res, depth_source="uploaded",
                        depth_correction=mode)
        errs, raw, acc, secs = [], [], 0, []
        for s0 in de.batch_starts(len(frames)):
            idx = list(range(s0, min(s0 + 6, len(frames))))
            _CURRENT.update(gt=np.stack([gt[i] for i in idx]), tag=f"{kind}/{model}/{seed}/{s0}", on=mode == modes[0])
            sm = build_submap(f"s{s0}", [frames[i] for i in idx], cfg, None, matcher, d_max=None,
                              prediction=_pred([frames[i] for i in idx], res))
            dc = sm.diagnostics.get("depth_correction") or {}
            acc += int(np.sum(dc.get("accepted") or [0]))
            secs.append(sm.timings.get("depth_correction", 0.0))
            fe = [affine_errors(sm.depth[k], gt[i]) for k, i in enumerate(idx)]
            errs += [e for e in fe if e is not None]
            uploaded = (resize_depth(np.asarray(frames[i].depth), gt[i].shape[::-1]) for i in idx)
            raw += [e for e in (affine_errors(u, gt[i]) for u, i in zip(uploaded, idx, strict=True)) if e is not None]
            if verbose:
                fo = sm.diagnostics.get("frame_opt") or {}
                print(f"<!-- {kind} {model} s{seed} {mode} submap {s0}: dc {dc.get('reason')} "
                      f"held-out {dc.get('residual_before')} -> {dc.get('residual_after')} "
                      f"gain {np.round(dc.get('per_frame_gain') or [], 2).tolist()} "
                      f"shift {np.round(np.asarray(dc.get('shift') or []) * 100, 2).tolist()} "
                      f"scale err {np.round([100 * e[0] if e else -1 for e in fe], 2).tolist()} "
                      f"shift err {np.round([100 * e[1] if e else -1 for e in fe], 2).tolist()} "
                      f"within3 {np.round([100 * e[3] if e else -1 for e in fe], 1).tolist()} "
                      f"fo {np.round(fo.get('scales') or [], 4).tolist()} -->", flush=True)
        E, R = np.array(errs), np.array(raw)
        out[mode] = {"E": E.mean(0), "Ew": E.max(0), "R": R.mean(0), "accepted": acc, "frames": len(E),
                     "seconds": float(np.mean(secs))}
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--kinds", default="room")
    p.add_argument("--models", default="affine_warp")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--modes", default="off,tilt_metric")
    p.add_argument("--verbose", action="store_true")
    p.add_argument("--capture", default="")
    p.add_argument("--res", type=int, default=252)
    a = p.parse_args()
    modes = a.modes.split(",")
    print("| kind | model | seed | mode | scale err % mean / worst | shift err % mean / worst | rest rms % | "
          "within 3 cm % | accepted | ms |")
    print("|---" * 10 + "|")
    for kind in a.kinds.split(","):
        for model in a.models.split(","):
            for seed in range(a.seed0, a.seed0 + a.seeds):
                t0 = time.perf_counter()
                r = run(kind, seed, model, modes, res=a.res, verbose=a.verbose)
                for mode in modes:
                    x = r[mode]
                    E, Ew = 100 * x["E"], 100 * x["Ew"]
                    print(f"| {kind} | {model} | {seed} | {mode} | {E[0]:.2f} / {Ew[0]:.2f} | {E[1]:.2f} / "
                          f"{Ew[1]:.2f} | {E[2]:.2f} | {E[3]:.1f} | {x['accepted']} of {x['frames']} | "
                          f"{1000 * x['seconds']:.0f} |", flush=True)
                R = 100 * r[modes[0]]["R"]
                print(f"<!-- raw input: scale {R[0]:.2f} shift {R[1]:.2f} rest {R[2]:.2f} within3 {R[3]:.1f}"
                      f" ({time.perf_counter() - t0:.0f} s) -->", flush=True)
    if a.capture:
        import pickle

        with open(a.capture, "wb") as f:
            pickle.dump(CAPTURE, f)


if __name__ == "__main__":
    main()
