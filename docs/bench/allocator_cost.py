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
import time
from collections.abc import Callable

import cv2
import numpy as np
import torch

from scarf_service.bench.fusion_bench import make_submap
from scarf_service.engine.depth_correction import fit_depth_correction
from scarf_service.engine.fusion import fuse_frames


def cpu_ms(fn: Callable[[], object], repeats: int) -> float:
    """Median thread-CPU milliseconds of ``fn`` over ``repeats`` calls after one warm-up call."""
    fn()
    ts = []
    for _ in range(repeats):
        c0 = time.thread_time()
        fn()
        ts.append(time.thread_time() - c0)
    return round(1e3 * float(np.median(ts)), 1)


def main() -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    sub = make_submap()
    args = sub.arrays()
    faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    res = {"fusion_ms": cpu_ms(lambda: fuse_frames(*args), 7),
           "depth_correction_ms": cpu_ms(lambda: fit_depth_correction(sub.depth, sub.valid, sub.K,
                                                                       sub.T_world_cam, "tilt"), 3),
           "minor_faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0,
           "load_avg": os.getloadavg()[0],
           "env": {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")}}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
