"""CPU cost and decisions of ``engine.depth_correction.fit_depth_correction``, old code against new, on the same
inputs (docs/benchmarks.md, "Per-frame depth correction", its "Cost" paragraph).

``capture OUT.pkl KINDS MODELS SEEDS [RES]``: runs ``depth_correction_dev.run`` (held-out worlds, RES px (252), mode
``tilt_metric``) and records every submap's inputs to the stage (depth, valid, K, T_world_cam, matches), printing
the dev table on the way. ``compare IN.pkl OLD.py [REPEATS]``: fits every captured submap with the module file
OLD.py and with the installed module, interleaved, one thread; per submap the thread CPU seconds
(``time.thread_time``, median of REPEATS), the accepted frames and the largest coefficient difference; also the
fusion benchmark's 504x378 submap and its 252 px version (``bench.fusion_bench.make_submap``). Run with
``OMP_NUM_THREADS=1``. ``cost IN.pkl OLD.py|new``: one implementation alone over every captured submap (run
the two in separate processes, alternately: in one process each one's allocations slow the other down).
"""

from __future__ import annotations

import importlib.util
import json
import os
import pickle
import sys
import time
from types import ModuleType
from typing import Any

import cv2
import numpy as np

import scarf_service.engine.pipeline as pipeline
from scarf_service.engine import depth_correction as new


def capture(out: str, kinds: str, models: str, seeds: int, res: int = 252) -> None:
    """Record the stage's inputs while the dev script's runs go through ``build_submap``."""
    sys.path.insert(0, os.path.dirname(__file__))
    import depth_correction_dev as dev  # type: ignore[import-not-found]

    rec: list[dict[str, Any]] = []
    orig = pipeline.fit_depth_correction

    def spy(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T: np.ndarray, mode: str, **kw: Any) -> Any:
        rec.append({"depth": np.array(depth), "valid": np.array(valid), "K": np.array(K), "T": np.array(T),
                    "mode": mode, "matches": list(kw.get("matches") or []), "tag": tag})
        return orig(depth, valid, K, T, mode, **kw)

    pipeline.fit_depth_correction = spy  # type: ignore[assignment]
    for kind in kinds.split(","):
        for model in models.split(","):
            for seed in range(seeds):
                tag = f"{kind}/{model}/{seed}"
                r = dev.run(kind, seed, model, ["tilt_metric"], res)["tilt_metric"]
                print(f"| {kind} | {model} | {seed} | tilt_metric | {100 * r['scale']:.2f} / "
                      f"{100 * r['scale_worst']:.2f} | {100 * r['tilt']:.2f} / {100 * r['tilt_worst']:.2f} | "
                      f"{100 * r['warp']:.2f} | {r['accepted']} of {r['frames']} |", flush=True)
    with open(out, "wb") as f:
        pickle.dump(rec, f)


def _load(path: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location("dc_old", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["dc_old"] = mod
    spec.loader.exec_module(mod)
    return mod


def _cpu(fn: Any, repeats: int) -> tuple[float, Any]:
    ts, res = [], None
    for _ in range(repeats):
        c0 = time.thread_time()
        res = fn()
        ts.append(time.thread_time() - c0)
    return float(np.median(ts)), res


def compare(path: str, old_path: str, repeats: int = 1) -> None:
    """Old against new on every captured submap (and the fusion benchmark's), interleaved."""
    from scarf_service.bench.fusion_bench import make_submap

    cv2.setNumThreads(1)
    old = _load(old_path)
    with open(path, "rb") as f:
        rec = pickle.load(f)
    sub = make_submap()
    for size in (504, 252):
        if size == 504:
            d, v, K = sub.depth, sub.valid, sub.K
        else:
            d = np.stack([cv2.resize(x, (252, 189), interpolation=cv2.INTER_NEAREST) for x in sub.depth])
            v = np.stack([cv2.resize(x.astype(np.uint8), (252, 189), interpolation=cv2.INTER_NEAREST) > 0
                          for x in sub.valid])
            K = sub.K.copy()
            K[:, :2] *= 0.5
        rec.append({"depth": d, "valid": v, "K": K, "T": sub.T_world_cam, "mode": "tilt_metric", "matches": [],
                    "tag": f"fusion_bench/{size}"})
    rows = []
    for r in rec:
        args = (r["depth"], r["valid"], r["K"], r["T"], r["mode"])
        mt = r["matches"]
        t_old, c_old = _cpu(lambda a=args, m=mt: old.fit_depth_correction(*a, matches=m), repeats)
        t_new, c_new = _cpu(lambda a=args, m=mt: new.fit_depth_correction(*a, matches=m), repeats)
        row = {"tag": r["tag"], "shape": list(r["depth"].shape), "old_s": round(t_old, 3), "new_s": round(t_new, 3),
               "old_accepted": c_old.accepted.astype(int).tolist(), "new_accepted": c_new.accepted.astype(int).tolist(),
               "same_decision": bool(np.array_equal(c_old.accepted, c_new.accepted)
                                     and c_old.reason == c_new.reason),
               "old_reason": c_old.reason[:60], "new_reason": c_new.reason[:60],
               "max_coeff_diff": float(np.max(np.abs(np.c_[c_old.log_scale, c_old.coeffs]
                                                     - np.c_[c_new.log_scale, c_new.coeffs]))),
               "gain_old": np.round(np.nan_to_num(c_old.per_frame_gain if c_old.per_frame_gain is not None
                                                  else np.zeros(0)), 3).tolist(),
               "gain_new": np.round(np.nan_to_num(c_new.per_frame_gain if c_new.per_frame_gain is not None
                                                  else np.zeros(0)), 3).tolist(),
               "load": round(os.getloadavg()[0], 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    acc = [r for r in rows if any(r["old_accepted"])]
    rej = [r for r in rows if not any(r["old_accepted"])]
    for name, rs in (("accepted", acc), ("rejected", rej)):
        for s in ("252", "504"):
            sel = [r for r in rs if str(r["shape"][2]) == s]
            if sel:
                print(f"{name} {s} px: {len(sel)} submaps, old {np.mean([r['old_s'] for r in sel]):.3f} s "
                      f"(max {np.max([r['old_s'] for r in sel]):.3f}), new {np.mean([r['new_s'] for r in sel]):.3f} s "
                      f"(max {np.max([r['new_s'] for r in sel]):.3f})")
    print(f"same decisions: {sum(r['same_decision'] for r in rows)} of {len(rows)}; largest coefficient "
          f"difference {max(r['max_coeff_diff'] for r in rows):.2e}")


def cost(path: str, module: str) -> None:
    """Thread CPU seconds of one implementation (the module file ``module``, or "new": the installed one) over
    every captured submap, in a process of its own (the other implementation's allocations do not disturb it):
    mean / max per accepted and rejected submap (the decision as this implementation takes it)."""
    cv2.setNumThreads(1)
    mod = new if module == "new" else _load(module)
    with open(path, "rb") as f:
        rec = pickle.load(f)
    acc: list[float] = []
    rej: list[float] = []
    for r in rec:
        c0 = time.thread_time()
        c = mod.fit_depth_correction(r["depth"], r["valid"], r["K"], r["T"], r["mode"], matches=r["matches"])
        (acc if c.applied else rej).append(time.thread_time() - c0)
    out: dict[str, Any] = {"module": module, "load": round(os.getloadavg()[0], 2)}
    for name, xs in (("accepted", acc), ("rejected", rej)):
        out.update({f"{name}_n": len(xs), f"{name}_mean": round(float(np.mean(xs)), 3) if xs else None,
                    f"{name}_max": round(float(np.max(xs)), 3) if xs else None})
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    if sys.argv[1] == "capture":
        capture(sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5]), int(sys.argv[6]) if len(sys.argv) > 6 else 252)
    elif sys.argv[1] == "cost":
        cost(sys.argv[2], sys.argv[3])
    else:
        compare(sys.argv[2], sys.argv[3], int(sys.argv[4]) if len(sys.argv) > 4 else 1)
