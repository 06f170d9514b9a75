"""Benchmarks of in-submap point fusion on the analytic room.

Run on one core: ``OMP_NUM_THREADS=1 python -m scarf_service.bench.fusion_bench``.
Target: <= 60 ms for a 6-frame submap at 504x378 (the paper: 101 ms on a laptop GPU).
Measured (2-vCPU shared VM, load average 3-9 from other jobs): ``fuse_frames`` 84-100 ms process CPU
time (best of 15-40 runs), 1 143 072 valid pixels -> 366 668 points (67.9 % fused, 1 cm noise).
After the rewrite (per-frame distinct-target adds instead of one scatter-add, in-place projection,
no compaction before the scatter-min; bit-identical output), timed interleaved with the previous
code on the same machine at load average 5-13: best 62-72 ms against 82-91 ms (x0.73-0.79), median
69-85 ms against 89-109 ms. The 60 ms target is reached only at the low end of that load range.

Issue 12 (2026-12-18): the same code measured 72.8 ms (12-17) and 78-94 ms CPU here at load 12-24; and
with the allocator every ``scarf`` command has set since 12-18 (``scarf_service.process.tune_allocator``:
glibc's mmap threshold fixed at 128 KiB) 250-277 ms, 47 500 page faults and 140-156 ms of kernel time per
call: each of the ~30 image-sized temporaries per frame was a fresh mapping. The temporaries now live in a
per-thread workspace (``engine.fusion._Workspace``) and ``np.take`` writes into it unbuffered
(``mode="clip"``): bit-identical output, 78 ms / 106 ms CPU (default / scarf allocator, 420 / 8 200 faults)
at load ~21 against 94 / 277 ms for the code before. ``bench.runtime.submap_cost`` times it with the scarf
allocator (since 12-18 07:00 2 arenas and glibc's sliding threshold: ``process.tune_allocator``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np

from scarf_service.datasets.analytic import AnalyticScene, default_room, orbit_trajectory
from scarf_service.engine.fusion import fuse_frames, stack_frames


@dataclass
class SyntheticSubmap:
    """Rendered frames of the analytic room: depth/confidence (N, h, w) float32, valid (N, h, w) bool,
    colors (N, h, w, 3) uint8, K (N, 3, 3), T_world_cam (N, 4, 4), and the scene for ground truth."""

    depth: np.ndarray
    valid: np.ndarray
    confidence: np.ndarray
    colors: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    scene: AnalyticScene

    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.depth, self.valid, self.confidence, self.colors, self.K, self.T_world_cam


def make_submap(n_frames: int = 6, width: int = 504, height: int = 378, noise_m: float = 0.01,
                arc_deg: float = 60.0, seed: int = 0) -> SyntheticSubmap:
    """Render ``n_frames`` orbit views of ``default_room()`` (60 deg horizontal field of view) with
    additive Gaussian z-depth noise of ``noise_m`` (m) and random confidences in [1, 3)."""
    scene = default_room(seed)
    f = 0.5 * width / np.tan(np.deg2rad(30.0))
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    poses = orbit_trajectory(n_frames, arc_deg=arc_deg)
    rng = np.random.default_rng(seed)
    imgs, depths = zip(*(scene.render(K, width, height, T) for T in poses), strict=True)
    depth = np.stack(depths).astype(np.float32)
    valid = depth > 0
    depth = np.where(valid, depth + rng.normal(0.0, noise_m, depth.shape).astype(np.float32), 0.0)
    valid &= depth > 0
    conf = rng.uniform(1.0, 3.0, depth.shape).astype(np.float32)
    return SyntheticSubmap(depth.astype(np.float32), valid, conf, np.stack(imgs),
                           np.repeat(K[None], n_frames, axis=0), poses, scene)


def bench_fusion(repeats: int = 10) -> dict:
    """Time ``fuse_frames`` (default settings) on a 6-frame 504x378 submap: wall and process CPU
    seconds (best and median; CPU time is what one core spends, robust to a shared machine)."""
    sub = make_submap()
    args = sub.arrays()
    out = fuse_frames(*args)  # warm-up
    times, cpu = [], []
    for _ in range(max(1, int(repeats))):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fuse_frames(*args)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t_stack = []
    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        stack_frames(*args)
        t_stack.append(time.perf_counter() - t0)
    return {
        "frames": 6, "width": 504, "height": 378, "repeats": len(times),
        "fuse_min_s": float(np.min(times)), "fuse_median_s": float(np.median(times)),
        "fuse_cpu_min_s": float(np.min(cpu)), "fuse_cpu_median_s": float(np.median(cpu)),
        "stack_median_s": float(np.median(t_stack)),
        "n_input": out.n_input, "n_points": out.n_points, "fused_fraction": out.fused_fraction,
    }


def neighbours_study(neighbours: tuple[int, ...] = (1, 2, 3), noise_m: float = 0.01, repeats: int = 3
                     ) -> dict:
    """Point reduction, mean distance to the true surface and time of fusion with several neighbours."""
    sub = make_submap(noise_m=noise_m)
    args = sub.arrays()
    base = stack_frames(*args)
    err = float(sub.scene.distance_to_surface(base.points).mean())
    res: dict = {"noise_m": noise_m, "unfused_mean_dist_m": err, "n_input": base.n_input}
    for k in neighbours:
        cpu = []
        for _ in range(repeats):
            c0 = time.process_time()
            out = fuse_frames(*args, neighbours=k)
            cpu.append(time.process_time() - c0)
        dist = sub.scene.distance_to_surface(out.points)
        res[f"k{k}"] = {"fused_fraction": out.fused_fraction, "n_points": out.n_points,
                        "mean_dist_m": float(dist.mean()), "p90_dist_m": float(np.quantile(dist, 0.9)),
                        "cpu_min_s": float(np.min(cpu))}
    return res


def main() -> None:
    print(json.dumps({"bench_fusion": bench_fusion(10),
                      "neighbours_study": [neighbours_study(noise_m=s) for s in (0.005, 0.01, 0.02)]}, indent=2))


if __name__ == "__main__":
    main()
