"""SIFT extraction settings against accuracy and cost at the 504 px processing grid (issue 12's cost target):
7-Scenes redkitchen (46 frames, stride 7, as ``bench.quality``), the Kinect depth corrupted per batch by
``sim.gfm.simulate_gfm_depth`` (seeds 0..S-1; "kinect": the Kinect depth as it is), GT poses, batch 6, every
frame a keyframe, row "full", processing resolution 504, scored as ``bench.quality.evaluate_run`` (union, 25th
percentile confidence filter, 2 cm voxels, 3 cm). Variants interleaved per seed; per run the precision / error /
recall, the matching stage's thread CPU per submap (of it the extraction) and the verified matches per submap.

    OMP_NUM_THREADS=1 .venv/bin/python docs/bench/feature_resolution_7scenes.py OUT.json [--seeds 3] [--kinect]
        [--no-baseline] [--variants '[{"name": "378", "extra": {"feature_resolution": 378}, "sift": {}}]']

``extra``: MapConfig fields; ``sift``: ``SiftMatcher`` constructor defaults for that variant (the registry's
matcher is built anew per variant).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.bench.quality import (
    ABLATION_ROWS,
    SIZES,
    _config,
    corrupt_per_batch,
    evaluate_run,
    load_scene,
    map_frames,
)
from scarf_service.engine.matching import registry
from scarf_service.engine.matching.sift import SiftMatcher

BASE = [{"name": "baseline", "extra": {}, "sift": {}}]
_DEFAULTS = SiftMatcher.__init__.__defaults__
_NAMES = ("max_features", "ratio", "contrast_threshold", "edge_threshold", "rootsift", "min_keypoints",
          "weak_contrast_threshold")


def _set_sift(kw: dict[str, Any]) -> None:
    """SiftMatcher's constructor defaults with ``kw`` changed; the registry's cached matcher dropped."""
    assert _DEFAULTS is not None
    d = dict(zip(_NAMES, _DEFAULTS, strict=True))
    d.update(kw)
    SiftMatcher.__init__.__defaults__ = tuple(d[k] for k in _NAMES)
    registry.clear_matcher_cache()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--kinect", action="store_true", help="also the uncorrupted Kinect depth")
    p.add_argument("--resolution", type=int, default=504)
    p.add_argument("--variants", default="[]", help="JSON list of {name, extra, sift} (after the baseline)")
    p.add_argument("--no-baseline", action="store_true", help="only the variants (the baseline repeats exactly)")
    a = p.parse_args()
    variants = ([] if a.no_baseline else BASE) + json.loads(a.variants)
    sc = next(s for s in SIZES["default"].scenes if s.name == "7scenes")
    scene = load_scene(sc)
    depths: list[tuple[str, Any]] = [(f"seed{s}", s) for s in range(a.seeds)]
    depths += [("kinect", None)] if a.kinect else []
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="scarf-fr-") as tmp:
        k = 0
        for tag, seed in depths:
            frames = scene.frames if seed is None else corrupt_per_batch(scene.frames, 6, seed)
            for v in variants:
                k += 1
                _set_sift(v.get("sift") or {})
                run = map_frames(frames, Path(tmp) / f"run{k}",
                                 _config(6, a.resolution, **{**ABLATION_ROWS["full"], **(v.get("extra") or {})}),
                                 name=f"fr {tag} {v['name']}")
                m = evaluate_run(run, scene, chunks=False)
                g = m["global"]
                cpu = run.stage_cpu_seconds()
                ver = [((s.get("diagnostics") or {}).get("frame_matches") or {}).get("sparse") or [0]
                       for s in run.submaps]
                row = {"depth": tag, "variant": v["name"], "precision": g["precision"], "error": g["error"],
                       "recall": g["recall"], "matching_cpu": cpu.get("matching", 0.0),
                       "features_cpu": cpu.get("features", 0.0),
                       "sparse_matches": float(np.mean([sum(x) for x in ver])),
                       "submaps": len(run.submaps), "load": round(os.getloadavg()[0], 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    _set_sift({})
    out: dict = {"rows": rows, "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    for v in variants:
        sel = [r for r in rows if r["variant"] == v["name"] and r["depth"] != "kinect"]
        if sel:
            out[v["name"]] = {k2: {"mean": float(np.mean([r[k2] for r in sel])),
                                   "worst": float((min if k2 in ("precision", "recall") else max)(r[k2] for r in sel))}
                              for k2 in ("precision", "error", "recall", "matching_cpu", "features_cpu",
                                         "sparse_matches")}
            print(v["name"], json.dumps(out[v["name"]]), flush=True)
    a.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
