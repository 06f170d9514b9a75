"""Engine CPU by allocator policy (docs/benchmarks.md, "Allocator fixed afterwards"): fusion and the tilt depth
correction of the fusion benchmark's 504x378 6-frame submap, one thread (CPU ms of the thread, median), with the
minor page faults of the whole run. Run it under each environment, e.g.::

    for e in "" "MALLOC_ARENA_MAX=2" "MALLOC_ARENA_MAX=2 MALLOC_MMAP_THRESHOLD_=131072"; do
      env $e OMP_NUM_THREADS=1 NUMPY_MADVISE_HUGEPAGE=0 .venv/bin/python docs/bench/allocator_cost.py; done
"""

from __future__ import annotations

import json
import os
import resource

import cv2
import torch

from scarf_service.bench.fusion_bench import make_submap
from scarf_service.bench.runtime import cpu_ms
from scarf_service.engine.depth_correction import fit_depth_correction
from scarf_service.engine.fusion import fuse_frames


def main() -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    sub = make_submap()
    args = sub.arrays()
    faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    res = {"fusion_ms": round(cpu_ms(lambda: fuse_frames(*args), 7)["cpu_median_ms"], 1),
           "depth_correction_ms": round(cpu_ms(lambda: fit_depth_correction(sub.depth, sub.valid, sub.K,
                                                                             sub.T_world_cam, "tilt"), 3)
                                        ["cpu_median_ms"], 1),
           "minor_faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0,
           "load_avg": os.getloadavg()[0],
           "env": {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")}}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
