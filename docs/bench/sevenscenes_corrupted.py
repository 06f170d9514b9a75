"""The 7-Scenes corrupted-depth rows of the quality benchmark alone (``bench.quality``, Table 1 and Table 2's
"uploaded GFM-corrupted" row): 7-Scenes redkitchen, 46 frames (stride 7), the Kinect depth corrupted per batch by
``sim.gfm.simulate_gfm_depth`` (seed 0), GT poses, 252 px, rows direct aggregation and full (optionally the
ablation rows), at batch 6 and 11, scored as ``bench.quality.evaluate_run`` does (union of submaps, the
25th-percentile confidence filter, 2 cm voxels, 3 cm; chunk-wise for full at batch 6).

    OMP_NUM_THREADS=1 .venv/bin/python docs/bench/sevenscenes_corrupted.py OUT.json [--batches 6,11] [--rows all]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from scarf_service.bench.quality import (
    ABLATION_ROWS,
    SIZES,
    _config,
    corrupt_per_batch,
    evaluate_run,
    load_scene,
    map_frames,
)


def _common_record(s: dict) -> dict:
    """The common stage's decision in one submap's record: model, reason, C (and the shift), applied shift."""
    dc = (s.get("diagnostics") or {}).get("depth_correction") or {}
    c = dc.get("common") or {}
    return {"reason": c.get("reason"), "model": c.get("model"), "theta": c.get("theta"),
            "shift_theta": c.get("shift_theta"), "shift_std": c.get("shift_std"), "shift_reason": c.get("shift_reason"),
            "heldout_cost": c.get("heldout_cost"), "inv_shift": (dc.get("inv_shift") or [None])[0]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--batches", default="6,11")
    p.add_argument("--rows", default="direct aggregation,full", help="comma-separated, or 'all'")
    p.add_argument("--extra", default="{}", help="JSON: MapConfig fields added to every row")
    p.add_argument("--repeat", type=int, default=1, help="map every row this many times (rerun noise)")
    a = p.parse_args()
    spec = SIZES["default"]
    sc = next(s for s in spec.scenes if s.name == "7scenes")
    rows = list(ABLATION_ROWS) if a.rows == "all" else a.rows.split(",")
    extra = json.loads(a.extra)
    t0, c0 = time.perf_counter(), time.process_time()
    scene = load_scene(sc)
    res: dict = {"scene": sc.source, "frames": len(scene.frames), "rows": {}}
    with tempfile.TemporaryDirectory(prefix="scarf-7s-") as tmp:
        k = 0
        for B in (int(b) for b in a.batches.split(",")):
            corrupted = corrupt_per_batch(scene.frames, B, 0)
            for row in rows:
                for rep in range(a.repeat):
                    k += 1
                    run = map_frames(corrupted, Path(tmp) / f"run{k}",
                                     _config(B, spec.resolution, **{**ABLATION_ROWS[row], **extra}),
                                     name=f"7scenes B{B} {row}")
                    m = evaluate_run(run, scene, chunks=(row == "full" and B == 6))
                    m["common_held"] = [(s.get("diagnostics") or {}).get("common_pinned") for s in run.submaps]
                    m["common"] = [_common_record(s) for s in run.submaps]
                    m["frame_resolve"] = [((s.get("diagnostics") or {}).get("frame_resolve") or {}).get("applied")
                                          for s in run.submaps]
                    res["rows"][f"B{B} {row}" + (f" #{rep}" if rep else "")] = m
                    g = m["global"]
                    print(f"7scenes B={B} {row}: P {100 * g['precision']:.1f} E {100 * g['error']:.2f} cm R "
                          f"{100 * g['recall']:.1f} ({run.seconds:.0f} s)", flush=True)
    res["seconds"], res["cpu_seconds"] = time.perf_counter() - t0, time.process_time() - c0
    a.out.write_text(json.dumps(res, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
