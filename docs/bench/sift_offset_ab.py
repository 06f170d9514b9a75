"""The held-out generalization benchmark with OpenCV's raw SIFT keypoints, i.e. without the quarter-pixel
correction of ``engine.matching.sift.OPENCV_SIFT_OFFSET_PX``: the "before" of docs/benchmarks.md, "SIFT
keypoints in K's pixel convention". Arguments are those of ``python -m scarf_service.bench.generalization``
(use ``--jobs 1``: the patch holds in this process only)::

    OMP_NUM_THREADS=1 .venv/bin/python docs/bench/sift_offset_ab.py --size default --seeds 4 --ablation-seeds 0 \\
        --kinds room,closeup,rotation,flat --models gfm_tilt,heavy_tail,uninformative,affine_warp --rows full \\
        --jobs 1 --out DIR
"""

from __future__ import annotations

import runpy
import sys

import scarf_service.engine.matching.sift as sift

if __name__ == "__main__":
    sift.OPENCV_SIFT_OFFSET_PX = 0.0
    sys.argv[0] = "generalization"
    runpy.run_module("scarf_service.bench.generalization", run_name="__main__")
