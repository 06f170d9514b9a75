"""CPU cost of ``engine.denoise.denoise_depth`` per 6-frame submap (thread CPU time, median of REPEAT calls): the
held-out room (seed 0, first batch) at the benchmark's 252 px grid with ``uninformative`` depth (stage applied) and
exact depth (gated off), and at 504 px: the same world rendered at 640x480 is not cached, so a 504x378 synthetic
scene (a slanted plane and a step, 1 % noise / exact). The speckle filter runs first, as in the pipeline.

    .venv/bin/python docs/bench/noise_cost.py
"""

from __future__ import annotations

import time
import zlib

import numpy as np

from scarf_service.bench.generalization import default_cache_dir, load_world
from scarf_service.engine.denoise import denoise_depth
from scarf_service.engine.filtering import speckles
from scarf_service.engine.resize import processing_size, resize_depth
from scarf_service.sim import depth_errors as de

REPEAT = 15


def cost_ms(depth: np.ndarray) -> tuple[float, int]:
    valid = (depth > 0) & ~speckles(depth, depth > 0)
    r = denoise_depth(depth, valid)
    t = []
    for _ in range(REPEAT):
        c0 = time.thread_time()
        denoise_depth(depth, valid)
        t.append(time.thread_time() - c0)
    return 1000 * float(np.median(t)), int(r.applied.sum())


def main() -> None:
    w = load_world("room", 0, 21, 320, 240, default_cache_dir())
    size = processing_size(320, 240, 252)
    for model in ("uninformative", "exact"):
        if model == "exact":
            d = w.depth_gt[:6]
        else:
            d, _, _, _ = de.corrupt_batches(w.depth_gt[:6], model, zlib.crc32(f"room/{model}/0".encode()), 6)
        d = np.stack([resize_depth(x, size) for x in d]).astype(np.float32)
        ms, n = cost_ms(d)
        print(f"room {model} {d.shape[2]}x{d.shape[1]}: {ms:.1f} ms CPU per 6 frames ({n} denoised)")
    h, wd = 378, 504
    v, u = np.mgrid[0:h, 0:wd].astype(np.float64)
    D = 1.0 / (0.3 + 0.00025 * u + 0.00015 * v)
    D[:, 300:] = 1.5
    D = np.stack([D] * 6)
    rng = np.random.default_rng(0)
    for sig in (0.01, 0.0):
        ms, n = cost_ms((D * (1.0 + sig * rng.standard_normal(D.shape))).astype(np.float32))
        print(f"synthetic {sig:.0%} noise {wd}x{h}: {ms:.1f} ms CPU per 6 frames ({n} denoised)")


if __name__ == "__main__":
    main()
