"""Benchmarks of the map-level stages: submap scale optimization, global map assembly, PLY size.

Also holds ``analytic_submaps``: exact synthetic submaps (one point per valid pixel, no fusion) from the
analytic room, shared by the tests of these stages and usable by anyone who needs ground-truth submaps.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python -m scarf_service.bench.global_bench``.

Measured on the shared 2-vCPU VM (process CPU seconds, best / median, timed interleaved with the
previous code at load average 5-13):

- submap scale windows: latest 3 1.4 / 1.7 ms (was 2.8 / 3.3), latest 10 5.2 / 5.8 ms (was 9.2 / 10.5),
  all 500 submaps 0.42 / 0.43 s (was 0.62 / 0.65): each LM step evaluates a factor once (the
  linearization reuses the error evaluation at the same scales), scalar 2x2 algebra, cheaper medians.
- assembly of 10 M points (warm): image layout 1.11 / 1.20 s (was 1.55 / 2.13), random layout
  (7.3 M voxels) 3.0 / 3.1 s (was 3.9 / 3.9). Wall time on this box follows the load: 2.1-2.2 s at
  load 6 (image), 6-7 s at load 10-12 for both versions.
"""

from __future__ import annotations

import functools
import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scarf_service.datasets.analytic import AnalyticScene, default_room, orbit_trajectory
from scarf_service.engine.types import Submap
from scarf_service.geometry.projection import backproject_depth
from scarf_service.geometry.se3 import invert_pose

if TYPE_CHECKING:  # (imported late where used: gtsam loads only when a submap benchmark runs)
    from scarf_service.engine.submap_scale import Formulation, SubmapLink


@dataclass
class AnalyticSequence:
    """Rendered frames: images (N, H, W, 3) uint8, depth (N, H, W) float32 z-depth (m), K (3, 3),
    poses (N, 4, 4) T_world_cam."""

    scene: AnalyticScene
    images: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    poses: np.ndarray


def render_sequence(poses: np.ndarray, *, width: int = 96, height: int = 72, fov_deg: float = 70.0,
                    scene: AnalyticScene | None = None) -> AnalyticSequence:
    """Render the analytic room (default: ``default_room(0)``) from poses (N, 4, 4)."""
    scene = default_room(0) if scene is None else scene
    f = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)
    imgs, deps = zip(*(scene.render(K, width, height, T) for T in poses), strict=True)
    return AnalyticSequence(scene, np.stack(imgs), np.stack(deps), K, np.asarray(poses, np.float64))


def submap_from_frames(submap_id: str, seq: AnalyticSequence, frame_idx: Sequence[int], *,
                       scale_error: float = 1.0, depth_noise: float = 0.0, seed: int = 0) -> Submap:
    """One submap from frames ``frame_idx`` of ``seq``: every valid pixel gives one point in the middle
    frame's camera frame, multiplied by ``scale_error`` (a wrong submap scale: its true scale is
    1 / scale_error). ``depth_noise``: relative Gaussian depth noise (e.g. 0.01 = 1%)."""
    rng = np.random.default_rng(seed)
    idx = list(frame_idx)
    anchor = idx[len(idx) // 2]
    T_anchor_world = invert_pose(seq.poses[anchor])
    depth = seq.depth[idx].copy()
    if depth_noise > 0:
        depth *= (1 + depth_noise * rng.standard_normal(depth.shape)).astype(np.float32)
    pts_all, col_all = [], []
    pixel_index = np.full(depth.shape, -1, np.int32)
    n = 0
    for j, fi in enumerate(idx):  # a loop over the submap's frames, vectorized over pixels
        ok = depth[j] > 0
        p_cam = backproject_depth(depth[j], seq.K)[ok]
        T = (T_anchor_world @ seq.poses[fi]).astype(np.float32)
        pts_all.append(p_cam @ T[:3, :3].T + T[:3, 3])
        col_all.append(seq.images[fi][ok])
        pixel_index[j][ok] = np.arange(n, n + ok.sum(), dtype=np.int32)
        n += int(ok.sum())
    points = (np.concatenate(pts_all) * scale_error).astype(np.float32)
    N = len(idx)
    return Submap(
        submap_id=submap_id, keyframe_ids=[f"kf{fi:04d}" for fi in idx], anchor_keyframe_id=f"kf{anchor:04d}",
        T_world_anchor=seq.poses[anchor].copy(), points=points, colors=np.concatenate(col_all),
        confidence=np.ones(n, np.float32), pixel_index=pixel_index, depth=depth * scale_error,
        depth_confidence=np.ones_like(depth), K=np.repeat(seq.K[None], N, 0),
        T_world_cam=seq.poses[idx].copy(),
        frame_scales=np.ones(N), scale=1.0)


def analytic_submaps(n_submaps: int, *, batch: int = 6, scale_errors: Sequence[float] | np.ndarray | None = None,
                     depth_noise: float = 0.0, width: int = 96, height: int = 72, arc_deg: float = 120.0,
                     seed: int = 0) -> tuple[list[Submap], AnalyticSequence]:
    """``n_submaps`` consecutive submaps of ``batch`` frames along an orbit of the analytic room, each
    sharing one frame with the next (the last of k is the first of k+1)."""
    n_frames = n_submaps * (batch - 1) + 1
    seq = render_sequence(orbit_trajectory(n_frames, arc_deg=arc_deg), width=width, height=height)
    errs = [1.0] * n_submaps if scale_errors is None else list(scale_errors)
    subs = [submap_from_frames(f"s{k:03d}", seq, range(k * (batch - 1), k * (batch - 1) + batch),
                               scale_error=errs[k], depth_noise=depth_noise, seed=seed + k)
            for k in range(n_submaps)]
    return subs, seq


def _chain_problem(n: int, m: int, seed: int = 0
                   ) -> tuple[dict[str, np.ndarray], dict[str, float], list[SubmapLink]]:
    """A synthetic chain of ``n`` submaps with ``m`` exact correspondences per consecutive pair: poses
    (``T_world_anchor`` (4, 4), metres), unit scales, links."""
    from scarf_service.engine.submap_scale import SubmapLink

    rng = np.random.default_rng(seed)
    poses: dict[str, np.ndarray] = {}
    scales: dict[str, float] = {}
    links: list[SubmapLink] = []
    ids = [f"s{k:04d}" for k in range(n)]
    for k, sid in enumerate(ids):
        T = np.eye(4)
        yaw = 0.05 * k
        T[:3, :3] = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        T[:3, 3] = [0.5 * k, 0.1 * np.sin(k), 0.0]
        poses[sid] = T
        scales[sid] = 1.0
    err = rng.uniform(0.9, 1.1, n)
    for k in range(n - 1):
        a, b = ids[k], ids[k + 1]
        w = poses[b][:3, 3] + rng.uniform(-2, 2, (m, 3)) + [0, 0, 3]
        pa = (w - poses[a][:3, 3]) @ poses[a][:3, :3] * err[k]
        pb = (w - poses[b][:3, 3]) @ poses[b][:3, :3] * err[k + 1]
        links.append(SubmapLink(a, b, pa.astype(np.float32), pb.astype(np.float32)))
    return poses, scales, links


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of one call: on a shared machine the CPU time is the
    better estimate of what one unloaded core needs."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def bench_submap_opt(repeats: int = 5) -> dict[str, float]:
    """Min (and median) wall and CPU seconds of a window of 3, a window of 10 (with a fixed neighbour)
    and a global solve over 500 submaps, 1000 correspondences per overlap."""
    from scarf_service.engine.submap_scale import optimize_submap_scales

    out: dict[str, float] = {}
    poses, scales, links = _chain_problem(500, 1000)
    ids = list(poses)
    cases = (("window3", ids[-3:], 3), ("window10", ids[-10:], 10), ("global500", None, None))
    for name, win, n_links in cases:
        sub = links if n_links is None else links[-n_links:]
        solve = functools.partial(optimize_submap_scales, poses, scales, sub, window=win)
        runs = [_timed(solve) for _ in range(repeats if n_links else max(1, repeats // 2))]
        out[f"{name}_wall_s"] = min(r[0] for r in runs)
        out[f"{name}_cpu_s"] = min(r[1] for r in runs)
        out[f"{name}_wall_median_s"] = float(np.median([r[0] for r in runs]))
        out[f"{name}_cpu_median_s"] = float(np.median([r[1] for r in runs]))
    return out


def _image_like_cloud(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Points (h*w, 3) float32 in scan order, as a depth image back-projects them: a wavy surface ~2 m
    ahead of the camera, 70 degree field of view."""
    f = 0.5 * w / np.tan(np.deg2rad(35.0))
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    z = 2.0 + 0.3 * np.sin(u / w * 6.0) * np.cos(v / h * 4.0)
    z += rng.normal(0, 0.005, (h, w)).astype(np.float32)
    return np.stack([(u - w / 2) / f * z, (v - h / 2) / f * z, z], -1).reshape(-1, 3).astype(np.float32)


def bench_assembly(n_points: int = 10_000_000, n_submaps: int = 200, voxel_size: float = 0.02,
                   layout: str = "image", repeats: int = 3) -> dict[str, float]:
    """Seconds to assemble ``n_points`` (in ``n_submaps`` submaps) into a confidence-filtered (25th
    percentile), voxelized global map: cold, warm (nothing moved), after moving 10% of the submaps,
    and without voxels (min and median wall and CPU seconds over ``repeats``: this machine is shared).
    ``layout``: "image" (scan-ordered surfaces of consecutive, overlapping submaps 5 cm apart, like
    real maps) or "random" (uniform points in 4 m cubes: worst case, almost no voxel holds two points).
    """
    from scarf_service.engine.global_map import GlobalMapAssembler, SubmapPoints

    rng = np.random.default_rng(0)
    per = n_points // n_submaps
    w = int(np.sqrt(per * 4 / 3))
    subs, poses, scales = {}, {}, {}
    for k in range(n_submaps):
        sid = f"s{k:04d}"
        if layout == "image":
            pts = _image_like_cloud(rng, w, per // w)
        else:
            pts = rng.uniform(-2, 2, (per, 3)).astype(np.float32)
        n = len(pts)
        subs[sid] = SubmapPoints(pts, rng.integers(0, 255, (n, 3), dtype=np.uint8),
                                 rng.uniform(0, 1, n).astype(np.float32))
        T = np.eye(4)
        T[:3, 3] = [0.05 * k if layout == "image" else 0.3 * k, 0, 0]
        poses[sid] = T
        scales[sid] = 1.0
    asm = GlobalMapAssembler()
    out: dict[str, float] = {"n_points": float(sum(len(s.points) for s in subs.values()))}
    out["cold_wall_s"], out["cold_cpu_s"] = _timed(lambda: asm.assemble(subs, poses, scales, voxel_size=voxel_size))
    out["output_points"] = float(len(asm.assemble(subs, poses, scales, voxel_size=voxel_size)))
    runs: dict[str, list[tuple[float, float]]] = {"warm": [], "moved10pct": [], "no_voxel": []}
    for r in range(repeats):
        runs["warm"].append(_timed(lambda: asm.assemble(subs, poses, scales, voxel_size=voxel_size)))
        for sid in list(subs)[r % 10:: 10]:
            poses[sid] = poses[sid].copy()
            poses[sid][:3, 3] += 0.01
        runs["moved10pct"].append(_timed(lambda: asm.assemble(subs, poses, scales, voxel_size=voxel_size)))
        runs["no_voxel"].append(_timed(lambda: asm.assemble(subs, poses, scales, voxel_size=None)))
    for name, rs in runs.items():
        out[f"{name}_wall_s"] = min(x[0] for x in rs)
        out[f"{name}_cpu_s"] = min(x[1] for x in rs)
        out[f"{name}_wall_median_s"] = float(np.median([x[0] for x in rs]))
        out[f"{name}_cpu_median_s"] = float(np.median([x[1] for x in rs]))
    return out


def bench_scale_accuracy(noise_levels: Sequence[float] = (0.0, 0.02, 0.05), n_submaps: int = 5
                         ) -> dict[str, float]:
    """Mean |s_est * error - 1| (absolute scale error, first submap anchored with the default weak
    anchor) of the "world" and "relative" residuals on analytic submaps with relative depth noise."""
    from scarf_service.engine.submap_scale import optimize_submap_scales, overlap_link

    errs = np.random.default_rng(1).uniform(0.9, 1.1, n_submaps)
    out: dict[str, float] = {}
    for noise in noise_levels:
        subs, _ = analytic_submaps(n_submaps, scale_errors=errs, depth_noise=noise, seed=5)
        links = [ln for a, b in itertools.pairwise(subs) if (ln := overlap_link(a, b))]
        poses = {s.submap_id: s.T_world_anchor for s in subs}
        forms: tuple[Formulation, ...] = ("world", "relative")
        for form in forms:
            res = optimize_submap_scales(poses, dict.fromkeys(poses, 1.0), links, formulation=form)
            est = np.array([res.scales[s.submap_id] for s in subs]) * errs
            out[f"{form}_noise{noise:g}_abs_err"] = float(np.mean(np.abs(est - 1)))
            out[f"{form}_noise{noise:g}_mean"] = float(np.mean(est))
    return out


def bench_ply_bytes_per_point(n_points: int = 100_000) -> dict[str, float]:
    """Stored map size per point (bytes) of our binary PLY, header included, and write speed."""
    from scarf_service.io.ply import ply_bytes

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(n_points, 3)).astype(np.float32)
    col = rng.integers(0, 255, (n_points, 3), dtype=np.uint8)
    conf = rng.uniform(size=n_points).astype(np.float32)
    t0 = time.perf_counter()
    data = ply_bytes(pts, col, conf)
    dt = time.perf_counter() - t0
    return {"bytes_per_point": len(data) / n_points, "write_s_per_million": dt * 1e6 / n_points}


def main() -> None:
    for name, fn in (("submap_opt", bench_submap_opt), ("scale_accuracy", bench_scale_accuracy),
                     ("assembly", bench_assembly), ("ply", bench_ply_bytes_per_point)):
        res = fn()
        print(name, {k: round(v, 4) for k, v in res.items()})


if __name__ == "__main__":
    main()
