"""Benchmark of the matching stage for one 6-frame submap at the processing resolution 504x378, one thread.

Stages timed separately: SIFT extraction (per frame), pair selection, pairwise matching (all selected
pairs), pose-aware verification (all pairs, with depth). Frames: the analytic room (default) or, with
``data_dir``, six 7-Scenes frames (every 6th of the 10 Hz subset: ~1.7 Hz keyframes) with their poses and
Kinect depth (evaluation use only).

Run: ``OMP_NUM_THREADS=1 python -m scarf_service.bench.matching_bench [--repeats 5] [--data DIR]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
import torch

from scarf_service.datasets.analytic import default_room, orbit_trajectory
from scarf_service.datasets.sevenscenes import read_depth_png, read_rgb
from scarf_service.engine.matching.pairs import select_pairs
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.matching.verify import verify_matches
from scarf_service.geometry.camera import scale_intrinsics

R = TypeVar("R")

BENCH_WIDTH, BENCH_HEIGHT = 504, 378
N_FRAMES = 6


def analytic_frames(
    n: int = N_FRAMES, width: int = BENCH_WIDTH, height: int = BENCH_HEIGHT
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Orbit renders of the analytic room: images (n, h, w, 3) uint8, depth (n, h, w) m, K (n, 3, 3),
    T_world_cam (n, 4, 4); 60 degree horizontal field of view, 0.1 m between frames."""
    scene = default_room(0)
    f = 0.5 * width / np.tan(np.deg2rad(30.0))
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    T = orbit_trajectory(n, arc_deg=5.0 * (n - 1))
    imgs, depths = zip(*(scene.render(K, width, height, t) for t in T), strict=True)
    return np.stack(imgs), np.stack(depths), np.repeat(K[None], n, axis=0), T


def sevenscenes_frames(
    data_dir: str | Path,
    n: int = N_FRAMES,
    step: int = 18,
    first: int = 0,
    width: int = BENCH_WIDTH,
    height: int = BENCH_HEIGHT,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``n`` 7-Scenes frames ``first, first + step, ...`` at (width, height), as :func:`analytic_frames`."""
    d = Path(data_dir)
    K0 = np.loadtxt(d / "camera-intrinsics.txt")
    imgs, depths, poses = [], [], []
    for i in range(first, first + n * step, step):
        img = read_rgb(d / f"frame-{i:06d}.color.jpg")
        h0, w0 = img.shape[:2]
        dep = read_depth_png(d / f"frame-{i:06d}.depth.png", 1000.0, invalid=65535)  # mm, 65535 invalid
        imgs.append(cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA))
        depths.append(cv2.resize(dep, (width, height), interpolation=cv2.INTER_NEAREST))
        poses.append(np.loadtxt(d / f"frame-{i:06d}.pose.txt"))
    K = scale_intrinsics(K0, width / w0, height / h0)
    return np.stack(imgs), np.stack(depths), np.repeat(K[None], n, axis=0), np.stack(poses)


def _time(fn: Callable[[], R], repeats: int) -> tuple[dict[str, float], R]:
    """(best and median seconds over ``repeats`` calls after a warm-up, the last call's result)."""
    out = fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return {"best_s": min(ts), "median_s": statistics.median(ts)}, out


def bench_matching(repeats: int = 5, data_dir: str | Path | None = None, max_features: int = 2000) -> dict:
    """Time SIFT extraction, pair selection, matching and verification for one 6-frame 504x378 submap on
    one CPU thread. Returns seconds (best, median over ``repeats``) per stage plus match counts."""
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    imgs, depth, K, T = analytic_frames() if data_dir is None else sevenscenes_frames(data_dir)
    sm = SiftMatcher(max_features=max_features)
    valid = depth > 0
    med = np.array([np.median(d[v]) if v.any() else 1.0 for d, v in zip(depth, valid, strict=True)])

    t_extract, feats = _time(lambda: [sm.extract(im) for im in imgs], repeats)
    t_pairs, pairs = _time(lambda: select_pairs(K, T, depth.shape[1:], med, max_previous=5), repeats)
    t_match, matches = _time(lambda: [sm.match(feats[i], feats[j]) for i, j in pairs], repeats)

    def verify() -> list:
        return [
            verify_matches(m, K[i], K[j], T[i], T[j], depth[i], depth[j])
            for m, (i, j) in zip(matches, pairs, strict=True)
        ]

    t_verify, verified = _time(verify, repeats)
    n_in = sum(st.n_in for _, st in verified)
    n_out = sum(st.n_out for _, st in verified)
    n = len(imgs)
    return {
        "source": "analytic" if data_dir is None else "7scenes",
        "resolution": [BENCH_WIDTH, BENCH_HEIGHT],
        "frames": n,
        "pairs": len(pairs),
        "keypoints_per_frame": float(np.mean([len(f) for f in feats])),
        "matches_per_pair": n_in / max(len(pairs), 1),
        "verified_share": n_out / max(n_in, 1),
        "extract_per_frame_s": t_extract["median_s"] / n,
        "extract_total": t_extract,
        "select_pairs": t_pairs,
        "match_all_pairs": t_match,
        "verify_all_pairs": t_verify,
        "total_median_s": t_extract["median_s"]
        + t_pairs["median_s"]
        + t_match["median_s"]
        + t_verify["median_s"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--data", default=None, help="7-Scenes folder (default: the analytic room)")
    args = ap.parse_args()
    print(json.dumps(bench_matching(args.repeats, args.data), indent=2))


if __name__ == "__main__":
    main()
