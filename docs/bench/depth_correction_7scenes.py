"""Does the depth-correction stage abstain on real sensor depth? 7-Scenes redkitchen (Kinect depth registered to
the colour camera, the dataset's poses; ``SCARF_7SCENES`` or ../shared/data/7scenes-redkitchen), batches of 6
keyframes (stride 7, 0.7 s apart) through ``engine.pipeline.build_submap`` per mode; prints per submap the frames
the stage corrected, its mode and reason.

    OMP_NUM_THREADS=1 .venv/bin/python docs/bench/depth_correction_7scenes.py --modes tilt_metric,tilt_metric_grid
"""

from __future__ import annotations

import argparse

import numpy as np

from scarf_service.bench.quality import SEVEN_SCENES_DIR
from scarf_service.datasets.sevenscenes import SevenScenesDataset
from scarf_service.engine.config import MapConfig
from scarf_service.engine.depth.uploaded import UploadedDepth
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.pipeline import build_submap


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--modes", default="tilt_metric,tilt_metric_grid")
    p.add_argument("--frames", type=int, default=46)
    p.add_argument("--res", type=int, default=252)
    a = p.parse_args()
    ds = SevenScenesDataset(SEVEN_SCENES_DIR, stride=7, frames=a.frames)
    frames = [ds.frame(i).to_engine_frame() for i in range(len(ds))]
    matcher = SiftMatcher()
    total = {m: [0, 0] for m in a.modes.split(",")}
    for s0 in range(0, len(frames) - 5, 5):
        batch = frames[s0:s0 + 6]
        for mode in total:
            cfg = MapConfig(batch_size=6, keyframe_selection="all", processing_resolution=a.res,
                            depth_source="uploaded", depth_correction=mode)
            sm = build_submap(f"s{s0}", batch, cfg, UploadedDepth(), matcher)
            dc = sm.diagnostics.get("depth_correction") or {}
            acc = int(np.sum(dc.get("accepted") or [0]))
            total[mode][0] += acc
            total[mode][1] += len(batch)
            print(f"submap {s0} {mode}: {acc} of {len(batch)} corrected, mode {dc.get('mode')}, "
                  f"{dc.get('reason')}", flush=True)
    for mode, (acc, n) in total.items():
        print(f"{mode}: {acc} of {n} frames corrected")


if __name__ == "__main__":
    main()
