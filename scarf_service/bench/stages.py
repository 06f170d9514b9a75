"""Stage benchmarks (one CPU core) and the synthetic submaps they, and the engine tests, run on.

``synthetic_submap`` renders frames of the analytic room (exact z-depth) and makes exact matches by
back-projecting sampled pixels of frame i with the true depth and projecting them into frame j
(visibility checked against frame j's depth). Timings are wall-clock milliseconds.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scarf_service.bench.frame_scale_variants import frame_scale_options
from scarf_service.datasets.analytic import AnalyticScene, default_room, look_at, orbit_trajectory
from scarf_service.engine.filtering import backproject_valid, filter_depth
from scarf_service.engine.frame_scale import PairMatches, optimize_frame_scales
from scarf_service.geometry.se3 import invert_pose

BENCH_WIDTH = 504
BENCH_HEIGHT = 378
VISIBILITY_REL_TOL = 0.02  # a transferred point is visible when within 2 % of frame j's depth


@dataclass
class SyntheticSubmap:
    """images ``(N, H, W, 3)`` uint8, depth ``(N, H, W)`` float32 exact z-depth (m, 0 = miss),
    K ``(N, 3, 3)``, T_world_cam ``(N, 4, 4)``, pairs: exact matches (plus outliers if asked)."""

    images: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    pairs: list[PairMatches]


def synthetic_poses(n: int, kind: str = "orbit", baseline: float = 0.1) -> np.ndarray:
    """``n`` camera-to-world poses (n, 4, 4) in the analytic room. ``orbit``: a 40-degree arc of radius
    1.2 m around the table; ``line``: a sideways translation with ``baseline`` metres between frames,
    looking at the far wall with a slight convergence."""
    if kind == "orbit":
        return orbit_trajectory(n, radius=1.2, arc_deg=40.0, start_deg=-110.0)
    if kind == "line":
        x = (np.arange(n) - (n - 1) / 2) * baseline
        return np.stack([look_at(np.array([xi, 0.0, -1.5]), np.array([0.3 * xi, 0.3, 2.5])) for xi in x])
    raise ValueError(f"unknown trajectory kind {kind!r}")


def exact_matches(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, i: int, j: int, n: int,
                  rng: np.random.Generator, outlier_fraction: float = 0.0) -> PairMatches:
    """Up to ``n`` exact matches from frame i (integer pixels) to frame j (sub-pixel), from exact depth
    ``(N, H, W)``; ``outlier_fraction`` of them get a random valid pixel of frame j instead."""
    _, H, W = depth.shape
    cand_v, cand_u = np.nonzero(depth[i] > 0)
    pick = rng.choice(len(cand_u), size=min(len(cand_u), 4 * n), replace=False)
    u, v = cand_u[pick].astype(np.float64), cand_v[pick].astype(np.float64)
    z = depth[i, cand_v[pick], cand_u[pick]].astype(np.float64)
    Ki, Kj = K[i], K[j]
    X = np.stack([(u - Ki[0, 2]) / Ki[0, 0] * z, (v - Ki[1, 2]) / Ki[1, 1] * z, z], axis=1)
    T_ji = invert_pose(T_world_cam[j]) @ T_world_cam[i]
    Y = X @ T_ji[:3, :3].T + T_ji[:3, 3]
    zj = Y[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uj = Kj[0, 0] * Y[:, 0] / zj + Kj[0, 2]
        vj = Kj[1, 1] * Y[:, 1] / zj + Kj[1, 2]
    ok = (zj > 1e-3) & (uj >= 0) & (uj <= W - 1) & (vj >= 0) & (vj <= H - 1)
    ui = np.clip(np.rint(np.nan_to_num(uj)).astype(np.int64), 0, W - 1)
    vi = np.clip(np.rint(np.nan_to_num(vj)).astype(np.int64), 0, H - 1)
    dj = depth[j, vi, ui]
    ok &= (dj > 0) & (np.abs(dj - zj) < VISIBILITY_REL_TOL * zj)
    sel = np.flatnonzero(ok)[:n]
    uv_i = np.stack([u[sel], v[sel]], 1).astype(np.float32)
    uv_j = np.stack([uj[sel], vj[sel]], 1).astype(np.float32)
    n_out = round(outlier_fraction * len(sel))
    if n_out:
        bad = rng.choice(len(sel), size=n_out, replace=False)
        vv, uu = np.nonzero(depth[j] > 0)
        r = rng.integers(0, len(uu), size=n_out)
        uv_j[bad] = np.stack([uu[r], vv[r]], 1).astype(np.float32)
    return PairMatches(i=i, j=j, uv_i=uv_i, uv_j=uv_j)


def synthetic_submap(n_frames: int = 6, width: int = BENCH_WIDTH, height: int = BENCH_HEIGHT, *,
                     trajectory: str = "orbit", baseline: float = 0.1, matches_per_pair: int = 300,
                     pairs_per_frame: int = 5, outlier_fraction: float = 0.0, seed: int = 0,
                     scene: AnalyticScene | None = None) -> SyntheticSubmap:
    """Render ``n_frames`` of the analytic room and match each frame with up to ``pairs_per_frame``
    previous ones (exact matches, ``outlier_fraction`` replaced by random pixels)."""
    scene = default_room(seed) if scene is None else scene
    rng = np.random.default_rng(seed)
    T = synthetic_poses(n_frames, trajectory, baseline)
    f = 0.8 * width
    K1 = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    K = np.repeat(K1[None], n_frames, axis=0)
    rendered = [scene.render(K1, width, height, T[k]) for k in range(n_frames)]
    images = np.stack([r[0] for r in rendered])
    depth = np.stack([r[1] for r in rendered]).astype(np.float32)
    pairs = [exact_matches(depth, K, T, i, j, matches_per_pair, rng, outlier_fraction)
             for i in range(n_frames) for j in range(max(0, i - pairs_per_frame), i)]
    return SyntheticSubmap(images, depth, K, T, pairs)


def _time(fn: Callable[[], object], repeats: int) -> dict:
    """Wall-clock median / p90 / min (ms) and the median process CPU time (ms; less sensitive to other
    processes on a shared machine)."""
    fn()  # warm-up (imports, caches)
    ts, cs = [], []
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
        cs.append((time.process_time() - c0) * 1e3)
    a = np.asarray(ts)
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)), "min_ms": float(a.min()),
            "cpu_median_ms": float(np.median(cs)), "repeats": len(a)}


def _one_thread() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # the stages timed here are numpy/GTSAM only
        pass


def bench_frame_scale(repeats: int = 20, formulation: str = "relative") -> dict:
    """Frame-scale optimization of a 6-frame 504x378 submap (each frame against its 5 previous ones,
    300 matches per pair, 10 % outliers, per-frame depth scale errors in [0.9, 1.1]).
    -> median/p90 ms, matches, iterations and the worst scale error after the solve."""
    _one_thread()
    sm = synthetic_submap(outlier_fraction=0.1)
    rng = np.random.default_rng(1)
    e = rng.uniform(-0.1, 0.1, len(sm.depth))
    depth = sm.depth * (1 + e[:, None, None]).astype(np.float32)
    valid = depth > 0
    options = frame_scale_options(formulation)
    res = optimize_frame_scales(depth, valid, sm.K, sm.T_world_cam, sm.pairs, options)
    out = _time(lambda: optimize_frame_scales(depth, valid, sm.K, sm.T_world_cam, sm.pairs, options), repeats)
    out.update({"stage": "frame_scale", "formulation": formulation, "pairs": len(sm.pairs),
                "n_matches": res.n_matches, "iterations": res.iterations,
                "max_scale_error": float(np.max(np.abs(res.scales * (1 + e) - 1)))})
    return out


def bench_filter_backproject(repeats: int = 20) -> dict:
    """Confidence filter (25th percentile, d_max) + back-projection to world points of a 6-frame 504x378
    submap -> median/p90 ms and the number of kept points."""
    _one_thread()
    rng = np.random.default_rng(0)
    n, h, w = 6, BENCH_HEIGHT, BENCH_WIDTH
    T = synthetic_poses(n)
    f = 0.8 * w
    K = np.repeat(np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])[None], n, axis=0)
    depth = rng.uniform(0.3, 6.0, (n, h, w)).astype(np.float32)
    conf = rng.uniform(0.0, 10.0, (n, h, w)).astype(np.float32)
    sky = np.zeros((n, h, w), bool)
    sky[:, : h // 10] = True

    def run() -> int:
        valid = filter_depth(depth, conf, percentile=25.0, d_max=5.0, sky=sky)
        pts, _ = backproject_valid(depth, valid, K, T)
        return len(pts)

    n_pts = run()
    out = _time(run, repeats)
    out.update({"stage": "filter_backproject", "points": n_pts, "pixels": n * h * w})
    return out


def _smooth_field(rng: np.random.Generator, n: int, h: int, w: int,
                  cells: tuple[int, int] = (3, 4)) -> np.ndarray:
    """Zero-mean, unit-std-per-cell low-frequency random fields (n, h, w): bilinear upsampling of a
    coarse ``cells`` grid (a stand-in for the spatially correlated error of a depth network)."""
    gy, gx = cells
    coarse = rng.normal(size=(n, gy + 1, gx + 1))
    y = np.linspace(0, gy, h)
    x = np.linspace(0, gx, w)
    y0 = np.minimum(y.astype(int), gy - 1)
    x0 = np.minimum(x.astype(int), gx - 1)
    fy = (y - y0)[:, None]
    fx = (x - x0)[None, :]
    c00 = coarse[:, y0][:, :, x0]
    c01 = coarse[:, y0][:, :, x0 + 1]
    c10 = coarse[:, y0 + 1][:, :, x0]
    c11 = coarse[:, y0 + 1][:, :, x0 + 1]
    return (c00 * (1 - fy) * (1 - fx) + c01 * (1 - fy) * fx + c10 * fy * (1 - fx) + c11 * fy * fx)


def _variants(formulations: tuple[str, ...], anchors: tuple[int | None, ...],
              translation_sigmas: tuple[float | None, ...]) -> list[tuple[str, int | None, float | None]]:
    """(formulation, anchor, translation_sigma) combinations; only "relative" has translation offsets."""
    out = []
    for f in formulations:
        for a in anchors:
            for t in (translation_sigmas if f == "relative" else (None,)):
                out.append((f, a, t))
    return out


def compare_formulations(*, trajectory: str = "line", baselines: tuple[float, ...] = (0.02, 0.05, 0.1, 0.3),
                         scale_error: float = 0.1, white_noise: float = 0.02, smooth_noise: float = 0.02,
                         pixel_noise: float = 0.5, outlier_fraction: float = 0.1, pose_noise_m: float = 0.0,
                         seeds: tuple[int, ...] = (0, 1, 2),
                         width: int = 160, height: int = 120, matches_per_pair: int = 200,
                         formulations: tuple[str, ...] = ("world3d", "relative", "logdepth"),
                         anchors: tuple[int | None, ...] = (None, 0),
                         translation_sigmas: tuple[float | None, ...] = (None, 0.02),
                         prior_sigma: float = 1.0) -> list[dict]:
    """Scale recovery of each formulation on noisy synthetic submaps (6 frames).

    Depth of frame i = exact * (1 + e_i) * (1 + white * N(0,1) per pixel + smooth * field), e_i uniform in
    +-``scale_error``; matches exact plus ``pixel_noise`` px Gaussian noise, ``outlier_fraction`` random;
    the optimizer gets translations with ``pose_noise_m`` Gaussian noise per axis.
    -> one row per (baseline, formulation, anchor): RMS and max over frames and seeds of
    |s_i (1 + e_i) - 1| (the remaining relative depth-scale error) and the median solved scale.
    """
    rows = []
    for b in baselines:
        subs = []
        for seed in seeds:
            sm = synthetic_submap(6, width, height, trajectory=trajectory, baseline=b,
                                  matches_per_pair=matches_per_pair, outlier_fraction=outlier_fraction,
                                  seed=seed)
            rng = np.random.default_rng(100 + seed)
            e = rng.uniform(-scale_error, scale_error, 6)
            noise = (white_noise * rng.normal(size=sm.depth.shape)
                     + smooth_noise * _smooth_field(rng, 6, height, width))
            depth = (sm.depth * (1 + e)[:, None, None] * (1 + noise)).astype(np.float32)
            depth[sm.depth <= 0] = 0
            for p in sm.pairs:
                p.uv_i = (p.uv_i + pixel_noise * rng.normal(size=p.uv_i.shape)).astype(np.float32)
                p.uv_j = (p.uv_j + pixel_noise * rng.normal(size=p.uv_j.shape)).astype(np.float32)
            if pose_noise_m > 0:  # the optimizer sees noisy SLAM translations
                sm.T_world_cam = sm.T_world_cam.copy()
                sm.T_world_cam[:, :3, 3] += pose_noise_m * rng.normal(size=(6, 3))
            subs.append((sm, depth, e))
        for form, anchor, ts in _variants(formulations, anchors, translation_sigmas):
            errs, meds = [], []
            for sm, depth, e in subs:
                res = optimize_frame_scales(depth, depth > 0, sm.K, sm.T_world_cam, sm.pairs, frame_scale_options(
                    form, anchor=anchor, translation_sigma=ts, prior_sigma=prior_sigma))
                errs.append(res.scales * (1 + e) - 1)
                meds.append(float(np.median(res.scales)))
            err = np.abs(np.concatenate(errs))
            rows.append({"baseline_m": b, "formulation": form, "anchor": anchor, "translation_sigma": ts,
                         "rms_err": float(np.sqrt(np.mean(err**2))), "max_err": float(err.max()),
                         "median_scale": float(np.median(meds))})
    return rows


def _sift_pairs(images: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, pairs_per_frame: int = 5,
                n_features: int = 2000, ratio: float = 0.8, epipolar_px: float = 2.0) -> list[PairMatches]:
    """OpenCV SIFT + ratio test, verified against the known poses (Sampson distance < ``epipolar_px``)."""
    import cv2

    sift = cv2.SIFT.create(nfeatures=n_features)
    feats = [sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in images]
    bf = cv2.BFMatcher(cv2.NORM_L2)
    out = []
    n = len(images)
    for i in range(n):
        for j in range(max(0, i - pairs_per_frame), i):
            (ki, di), (kj, dj) = feats[i], feats[j]
            if di is None or dj is None or len(ki) < 2 or len(kj) < 2:
                continue
            knn = bf.knnMatch(di, dj, k=2)
            good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
            if not good:
                continue
            uv_i = np.array([ki[m.queryIdx].pt for m in good], np.float64)
            uv_j = np.array([kj[m.trainIdx].pt for m in good], np.float64)
            T_ji = invert_pose(T_world_cam[j]) @ T_world_cam[i]
            t = T_ji[:3, 3]
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            F = np.linalg.inv(K[j]).T @ tx @ T_ji[:3, :3] @ np.linalg.inv(K[i])
            xi = np.c_[uv_i, np.ones(len(uv_i))]
            xj = np.c_[uv_j, np.ones(len(uv_j))]
            Fx = xi @ F.T
            Ftx = xj @ F
            num = np.einsum("mk,mk->m", xj, Fx) ** 2
            den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2
            ok = num / np.maximum(den, 1e-12) < epipolar_px**2
            out.append(PairMatches(i, j, uv_i[ok].astype(np.float32), uv_j[ok].astype(np.float32)))
    return out


def bench_7scenes_frame_scale(data_dir: str, starts: tuple[int, ...] = (0, 150, 300, 450, 600, 750),
                              step: int = 3, n_frames: int = 6, scale_error: float = 0.1, seed: int = 0,
                              formulations: tuple[str, ...] = ("world3d", "relative", "logdepth"),
                              anchors: tuple[int | None, ...] = (None, 0),
                              translation_sigmas: tuple[float | None, ...] = (None, 0.02),
                              matches: str = "sift", prior_sigma: float = 1.0) -> list[dict]:
    """Scale recovery on real 7-Scenes frames: Kinect depth (metric, consistent with the KinectFusion
    poses, colour-depth misregistration of a few pixels) scaled per frame by (1 + e_i). ``matches``:
    "sift" (OpenCV SIFT on the colour images, verified with the ground-truth poses; sees the
    misregistration) or "transfer" (pixels moved with the Kinect depth and poses: depth-consistent).
    ``starts``/``step`` are dataset frame numbers (the stored subset is every 3rd frame of a 30 Hz
    stream: step 3 = 0.1 s). -> per (formulation, anchor, translation_sigma, corrupted or not): RMS /
    max of |s_i (1 + e_i) - 1| over all frames of all submaps, the same after removing each submap's
    common factor (consistency), and the smallest solved scale."""
    from pathlib import Path

    from scarf_service.datasets.sevenscenes import read_depth_png, read_rgb

    root = Path(data_dir)
    K1 = np.loadtxt(root / "camera-intrinsics.txt")
    rng = np.random.default_rng(seed)
    subs = []
    for s0 in starts:
        ids = [s0 + k * step for k in range(n_frames)]
        imgs = np.stack([read_rgb(root / f"frame-{i:06d}.color.jpg") for i in ids])
        # millimetres, 0 and 65535 invalid
        depth = np.stack([read_depth_png(root / f"frame-{i:06d}.depth.png", 1000.0, invalid=65535) for i in ids])
        T = np.stack([np.loadtxt(root / f"frame-{i:06d}.pose.txt") for i in ids])
        U, _, Vt = np.linalg.svd(T[:, :3, :3])  # KinectFusion rotations are orthonormal to ~1e-4 only
        T[:, :3, :3] = U @ Vt
        K = np.repeat(K1[None], n_frames, axis=0)
        if matches == "sift":
            pairs = _sift_pairs(imgs, K, T)
        else:
            pairs = [exact_matches(depth, K, T, i, j, 300, rng) for i in range(n_frames)
                     for j in range(max(0, i - 5), i)]
        e = rng.uniform(-scale_error, scale_error, n_frames)
        baseline = float(np.median(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
        subs.append((depth, K, T, pairs, e, baseline))
    rows = []
    for form, anchor, ts in _variants(formulations, anchors, translation_sigmas):
        for corrupt in (False, True):
            errs, smin = [], []
            for depth, K, T, pairs, e, _ in subs:
                ee = e if corrupt else np.zeros_like(e)
                d = (depth * (1 + ee)[:, None, None]).astype(np.float32)
                res = optimize_frame_scales(d, d > 0, K, T, pairs, frame_scale_options(
                    form, anchor=anchor, translation_sigma=ts, prior_sigma=prior_sigma))
                errs.append(res.scales * (1 + ee) - 1)
                smin.append(float(res.scales.min()))
            err = np.abs(np.concatenate(errs))
            # consistency: the same after removing each submap's common factor (geometric mean)
            cons = np.abs(np.concatenate([(1 + x) / np.exp(np.mean(np.log1p(x))) - 1 for x in errs]))
            rows.append({"formulation": form, "anchor": anchor, "translation_sigma": ts, "corrupted": corrupt,
                         "rms_err": float(np.sqrt(np.mean(err**2))), "max_err": float(err.max()),
                         "rms_consistency_err": float(np.sqrt(np.mean(cons**2))),
                         "min_scale": float(min(smin)),
                         "median_baseline_m": float(np.median([s[5] for s in subs])),
                         "matches_per_pair": float(np.mean([len(p.uv_i) for s in subs for p in s[3]]))})
    return rows
