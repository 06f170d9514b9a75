"""Depth backend benchmark: seconds per 6-frame batch on the analytic scene.

``python -m scarf_service.bench.depth_bench --backend mvs --repeats 3 --resolution 252``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.engine.depth.base import DepthModel
from scarf_service.engine.resize import processing_size, resize_intrinsics
from scarf_service.errors import ConfigError

BATCH = 6
FULL_SIZE = (640, 480)
BACKENDS = ("uploaded", "mvs", "da3-small")


def _batch(resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Images (6, h, w, 3) at the processing grid, K (6, 3, 3), poses (6, 4, 4), exact depth on the
    grid (6, h, w) and at 640x480 (6, 480, 640) (the 'uploaded' input)."""
    W0, H0 = FULL_SIZE
    K0 = np.array([[0.8 * W0, 0, (W0 - 1) / 2], [0, 0.8 * W0, (H0 - 1) / 2], [0, 0, 1]])
    w, h = processing_size(W0, H0, resolution)
    K = resize_intrinsics(K0, (W0, H0), (w, h))
    scene = default_room(0)
    poses = orbit_trajectory(BATCH, arc_deg=50.0)
    small = [scene.render(K, w, h, T) for T in poses]
    full = [scene.render(K0, W0, H0, T)[1] for T in poses]
    return (np.stack([s[0] for s in small]), np.stack([K] * BATCH), poses, np.stack([s[1] for s in small]),
            np.stack(full))


def _make(backend: str, resolution: int) -> DepthModel:
    if backend == "uploaded":
        from scarf_service.engine.depth.uploaded import UploadedDepth

        return UploadedDepth()
    if backend == "mvs":
        from scarf_service.engine.depth.mvs import MVSDepth

        return MVSDepth(device="cpu")
    if backend == "da3-small":
        from scarf_service.engine.depth.da3 import DA3Depth

        return DA3Depth("da3-small", device="cpu", processing_resolution=resolution, allow_random_weights=True)
    raise ConfigError(f"unknown benchmark backend {backend!r}; expected one of {list(BACKENDS)}")


def bench_depth(backend: str, repeats: int, resolution: int) -> dict[str, Any]:
    """Time ``repeats`` predictions of one 6-frame batch (640x480 analytic frames resized to the long
    side ``resolution``) on this machine's CPU. ``backend``: uploaded | mvs | da3-small (random weights).

    Returns backend, grid [w, h], build_s, times_s (wall, list), median_s, min_s, cpu_s (process CPU
    seconds, all threads; stabler than wall on a shared machine), median_cpu_s, threads and, except for
    random-weight DA3, the median absolute relative depth error against the exact depth on pixels
    above the 25th confidence percentile.
    """
    import torch

    if repeats < 1:
        raise ConfigError(f"repeats must be >= 1, got {repeats}")
    images, K, poses, gt, gt_full = _batch(resolution)
    t0 = time.perf_counter()
    model = _make(backend, resolution)
    build_s = time.perf_counter() - t0
    times, cpu = [], []
    pred = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        pred = model.predict(images, K, poses, depth=gt_full if backend == "uploaded" else None)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    assert pred is not None
    out: dict[str, Any] = {
        "backend": backend,
        "grid": [int(images.shape[2]), int(images.shape[1])],
        "frames": BATCH,
        "build_s": build_s,
        "times_s": times,
        "median_s": float(np.median(times)),
        "min_s": float(np.min(times)),
        "cpu_s": cpu,
        "median_cpu_s": float(np.median(cpu)),
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    if backend != "da3-small":
        c = pred.confidence
        sel = (c > np.percentile(c[c > 0], 25)) & (gt > 0)
        if not sel.any():  # constant confidence (uploaded): every valid pixel
            sel = (c > 0) & (gt > 0)
        out["median_rel_error"] = float(np.median(np.abs(pred.depth - gt)[sel] / gt[sel]))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="seconds per 6-frame batch of a depth backend")
    ap.add_argument("--backend", choices=[*BACKENDS, "all"], default="all")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=252)
    args = ap.parse_args(argv)
    names = BACKENDS if args.backend == "all" else (args.backend,)
    for name in names:
        print(json.dumps(bench_depth(name, args.repeats, args.resolution)))


if __name__ == "__main__":
    main()
