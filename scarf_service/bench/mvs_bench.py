"""Raw quality of the plane-sweep MVS backend (issue 12 item 4), and the MVS map through the service.

``python -m scarf_service.bench.mvs_bench --raw --pipeline --seeds 0,1 --out out/mvs_bench.json``

Raw: the frames of a source (GT poses, exact / Kinect depth as the reference) are cut into the
pipeline's batches (6 frames, 1 shared), resized to the processing grid (long side 252) and given
to ``MVSDepth.predict``; per frame: share of all pixels with a depth (``kept``), and on the pixels
with a depth and a valid reference: share within 2 % (``rel2``) and within 3 cm (``abs3cm``) of
the reference, median relative error (``medrel``); the same after the pipeline's 25th-percentile
confidence cut (``*_p25``). Scenes: the synthetic room and corridor (several seeds), a close-up
batch (``closeup``: the room's back wall 0.2-0.6 m in front of a camera that moves 0.64 m), and
7-Scenes (every 7th frame of the 10 Hz subset, colour focal 525 px).

Registration (``--registration``; why 7-Scenes needed a loader fix, not an MVS fix): with the Kinect depth as
the reference, (a) ``edge_registration_score``: the near side of each frame's depth edges projected into
its own colour image under a depth-to-colour transform should land on colour edges (mean colour gradient
there / image mean); (b) ``pair_photometric_score``: the depth of frame a moved into the colour images of
a and a + 21 (0.7 s later, the bench's stride) with the poses: the correlation of the two high-passed
colour samples, for the colour camera at the depth camera's centre and orientation or at the measured
``SEVENSCENES_T_DEPTH_COLOR``, and with the colour images' time shifted against the poses.

Pipeline: ``bench.quality.map_frames`` with MVS depth, GT poses, every frame a keyframe, batches of
6 at 252; ``eval.recon.recon_metrics`` against the GT depth back-projected with the GT poses (3 cm,
2 cm voxels, 25th-percentile confidence filter), as ``bench quality`` does.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from scarf_service.datasets.base import FrameRecord
from scarf_service.engine.depth.base import DepthModel
from scarf_service.engine.resize import processing_size, resize_depth, resize_image, resize_intrinsics

RESOLUTION = 252
BATCH = 6
SEVEN_SCENES = "/work/shared/data/7scenes-redkitchen?stride=7"


def scene_sources(seeds: tuple[int, ...] = (0, 1, 2)) -> dict[str, str]:
    """Benchmark scene name -> dataset source (``closeup-S`` is built by ``closeup_frames``)."""
    out: dict[str, str] = {}
    for s in seeds:
        out[f"room-{s}"] = f"synthetic:room?frames=45&seed={s}&width=320&height=240&depth=gt"
        out[f"corridor-{s}"] = f"synthetic:corridor?frames=232&seed={s}&width=320&height=240&depth=gt"
        out[f"closeup-{s}"] = f"closeup:{s}"
    from scarf_service.bench.quality import SEVEN_SCENES_DIR

    out["7scenes"] = f"{SEVEN_SCENES_DIR}?stride=7"
    return out


def closeup_frames(seed: int = 0, n: int = 6, width: int = 320, height: int = 240) -> list[FrameRecord]:
    """``n`` frames of the synthetic room (``seed``) facing its back wall (z = 2.5 m): the camera moves
    0.64 m sideways while approaching from 0.6 m to 0.2 m (the wall fills the view; the widest baseline
    is ~3x the nearest depth, the case the old range missed)."""
    from scarf_service.datasets.synthetic import build_world, default_camera

    world = build_world("room", seed)
    cam = default_camera(width, height)
    frames = []
    for k in range(n):
        u = k / max(n - 1, 1)
        T = np.eye(4)
        yaw = np.deg2rad(-8.0 + 16.0 * u)
        T[:3, :3] = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        T[:3, 3] = [0.1 + 0.5 * u, 0.0, 2.5 - (0.6 - 0.4 * u)]
        img, d = world.render(cam.K, cam.width, cam.height, T)
        frames.append(FrameRecord(keyframe_id=f"closeup-{k}", timestamp=k / 3.0, camera=cam, T_world_cam=T,
                                  image=img, depth=None, T_world_cam_gt=T.copy(), depth_gt=d, index=k))
    return frames


def load_frames(source: str, n: int | None = None) -> list[FrameRecord]:
    """The first ``n`` frames of ``source`` (or ``closeup:SEED``) with the mapper's pose set to GT, no
    uploaded depth (``depth_gt`` kept as the reference)."""
    if source.startswith("closeup:"):
        return closeup_frames(int(source.split(":", 1)[1]))
    from scarf_service.datasets.loader import load_dataset

    ds = load_dataset(source)
    n = len(ds) if n is None else min(n, len(ds))
    out = []
    for i in range(n):
        f = ds.frame(i)
        assert f.depth_gt is not None and f.T_world_cam_gt is not None
        out.append(dataclasses.replace(f, T_world_cam=f.T_world_cam_gt.copy(), depth=None, confidence=None))
    return out


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 image (H, W) at pixel coordinates ``u``, ``v`` (M,)."""
    import cv2

    m = len(u)
    cols = 1024
    pad = (-m) % cols  # cv2.remap wants 2-D maps below 32767 on a side
    mu = np.pad(u.astype(np.float32), (0, pad)).reshape(-1, cols)
    mv = np.pad(v.astype(np.float32), (0, pad)).reshape(-1, cols)
    return np.asarray(cv2.remap(img, mu, mv, cv2.INTER_LINEAR)).ravel()[:m]


def _raw_7scenes(root: Path, num: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``num`` of a 7-Scenes folder: grey image (H, W) float32 in [0, 1], depth camera depth (H, W)
    metres (0 invalid), depth camera pose T_world_depth (4, 4)."""
    import cv2

    from scarf_service.datasets.sevenscenes import SEVENSCENES_DEPTH_INVALID, read_depth_png

    img = cv2.imread(str(root / f"frame-{num:06d}.color.jpg"), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(root / f"frame-{num:06d}.color.jpg")
    g = img.astype(np.float32) / 255.0
    d = read_depth_png(root / f"frame-{num:06d}.depth.png", 1000.0, SEVENSCENES_DEPTH_INVALID)
    return g, d, np.loadtxt(root / f"frame-{num:06d}.pose.txt")


def edge_registration_score(root: Path, nums: list[int], T_depth_color: np.ndarray, K_color: np.ndarray) -> float:
    """Mean colour gradient magnitude (relative to each image's mean) at the near side of the Kinect depth
    edges (a pixel whose neighbour 4 px away is > 10 % farther), projected into the same frame's colour image
    with ``T_depth_color`` (4, 4) and ``K_color`` (3, 3). Higher = depth and colour better registered."""
    import cv2

    K_d = np.loadtxt(root / "camera-intrinsics.txt")
    T_cd = np.linalg.inv(T_depth_color)
    total, count = 0.0, 0
    for n in nums:
        g, d, _ = _raw_7scenes(root, n)
        g = cv2.GaussianBlur(g, (0, 0), 1.0)
        mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        mag /= mag.mean()
        edge = np.zeros(d.shape, bool)
        for shift in ((0, 4), (0, -4), (4, 0), (-4, 0)):
            edge |= (d > 0) & (np.roll(d, shift, (0, 1)) > 1.1 * d)
        v, u = np.nonzero(edge)
        X = np.linalg.inv(K_d) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64) * d[v, u]
        p = K_color @ (T_cd[:3, :3] @ X + T_cd[:3, 3:4])
        uc, vc = p[0] / p[2], p[1] / p[2]
        ok = (uc > 1) & (uc < g.shape[1] - 2) & (vc > 1) & (vc < g.shape[0] - 2)
        total += float(_sample(mag, uc[ok], vc[ok]).sum())
        count += int(ok.sum())
    return total / max(count, 1)


def pair_photometric_score(root: Path, pairs: list[tuple[int, int]], T_depth_color: np.ndarray,
                           K_color: np.ndarray, time_shift: float = 0.0) -> float:
    """Correlation of the high-passed colour (grey minus a 4 px Gaussian blur) of frames a and b at the
    projections of a's Kinect depth (every 2nd pixel), moved with the poses: the colour camera of frame n sits
    at the depth camera pose of time n / 30 + ``time_shift`` s (interpolated over the folder's frames) times
    ``T_depth_color``. 1 = the two colour images agree exactly where the depth and poses say they should."""
    import cv2
    from scipy.spatial.transform import Rotation, Slerp

    from scarf_service.datasets.sevenscenes import SEVENSCENES_FPS

    K_d = np.loadtxt(root / "camera-intrinsics.txt")
    nums = np.array(sorted(int(f.name.split(".")[0].split("-")[1]) for f in root.glob("frame-*.pose.txt")))
    P = np.stack([np.loadtxt(root / f"frame-{n:06d}.pose.txt") for n in nums])
    t = nums / SEVENSCENES_FPS
    slerp = Slerp(t, Rotation.from_matrix(P[:, :3, :3]))

    def colour_pose(n: int) -> np.ndarray:
        tq = float(np.clip(n / SEVENSCENES_FPS + time_shift, t[0], t[-1]))
        T = np.eye(4)
        T[:3, :3] = slerp([tq]).as_matrix()[0]
        T[:3, 3] = [np.interp(tq, t, P[:, k, 3]) for k in range(3)]
        return T @ T_depth_color

    num = den_a = den_b = 0.0
    for a, b in pairs:
        _, d, T_wd = _raw_7scenes(root, a)
        v, u = np.mgrid[0:d.shape[0]:2, 0:d.shape[1]:2]
        z = d[v, u]
        m = z > 0
        Xd = np.linalg.inv(K_d) @ np.stack([u[m], v[m], np.ones(int(m.sum()))]) * z[m]
        Xw = T_wd[:3, :3] @ Xd + T_wd[:3, 3:4]
        samples, inside = [], np.ones(Xw.shape[1], bool)
        for n in (a, b):
            g = _raw_7scenes(root, n)[0]
            g = g - cv2.GaussianBlur(g, (0, 0), 4.0)
            T_cw = np.linalg.inv(colour_pose(n))
            p = K_color @ (T_cw[:3, :3] @ Xw + T_cw[:3, 3:4])
            zc = np.where(p[2] > 1e-6, p[2], 1.0)
            uc, vc = p[0] / zc, p[1] / zc
            inside &= (p[2] > 1e-6) & (uc > 1) & (uc < g.shape[1] - 2) & (vc > 1) & (vc < g.shape[0] - 2)
            samples.append(_sample(g, uc, vc))
        x, y = samples[0][inside], samples[1][inside]
        num += float(x @ y)
        den_a += float(x @ x)
        den_b += float(y @ y)
    return num / float(np.sqrt(den_a * den_b))


def registration_check(root: Path) -> dict[str, Any]:
    """Both registration scores on 7-Scenes (``root``) for the colour camera at the depth camera's centre and
    orientation (``identity``) and at the measured ``sevenscenes_T_depth_color()`` (``measured``), focal 525
    at the image centre; the pair score also with the colour images shifted by +-8 and +-33 ms."""
    from scarf_service.datasets.sevenscenes import SEVENSCENES_COLOR_FOCAL, sevenscenes_T_depth_color

    f = SEVENSCENES_COLOR_FOCAL
    K = np.array([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]])
    measured = sevenscenes_T_depth_color()
    out: dict[str, Any] = {}
    for off in (0, 12, 21):
        nums = list(range(off, 1000, 45))
        out[f"edge_from_{off}"] = {"identity": edge_registration_score(root, nums, np.eye(4), K),
                                   "measured": edge_registration_score(root, nums, measured, K)}
    pairs = [(a, a + 21) for a in range(27, 960, 60)]
    out["pairs_0.7s"] = {"identity": pair_photometric_score(root, pairs, np.eye(4), K),
                         "measured": pair_photometric_score(root, pairs, measured, K)}
    shifts = (-0.033, -0.008, 0.008, 0.033)
    out["pairs_0.7s_time_shift_measured"] = {
        f"{dt * 1000:+.0f} ms": pair_photometric_score(root, pairs, measured, K, dt) for dt in shifts}
    return out


def batch_starts(n: int, batch: int = BATCH) -> list[int]:
    """First frame of every pipeline batch (``batch`` frames, 1 shared) of an ``n``-frame sequence."""
    return [s for s in range(0, n, batch - 1) if n - s >= 2]


def _frame_metrics(d: np.ndarray, c: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Metrics of one predicted depth map (h, w) with confidence against the reference ``gt`` (0 invalid)."""
    out: dict[str, float] = {"kept": float((d > 0).mean())}
    pos = c[c > 0]
    thr = float(np.percentile(pos, 25)) if len(pos) else 0.0
    for suffix, sel in (("", d > 0), ("_p25", c > thr)):
        m = sel & (gt > 0)
        if not m.any():
            out.update({f"rel2{suffix}": float("nan"), f"abs3cm{suffix}": float("nan"),
                        f"medrel{suffix}": float("nan"), f"n{suffix}": 0.0})
            continue
        rel = np.abs(d[m] - gt[m]) / gt[m]
        out[f"rel2{suffix}"] = float(np.mean(rel <= 0.02))
        out[f"abs3cm{suffix}"] = float(np.mean(np.abs(d[m] - gt[m]) <= 0.03))
        out[f"medrel{suffix}"] = float(np.median(rel))
        out[f"n{suffix}"] = float(m.sum())
    out["gt_median"] = float(np.median(gt[gt > 0])) if (gt > 0).any() else float("nan")
    return out


def raw_quality(model: DepthModel, frames: list[FrameRecord], resolution: int = RESOLUTION,
                batch: int = BATCH) -> dict[str, Any]:
    """Per-frame raw metrics (``_frame_metrics``) of ``model`` over the pipeline's batches of ``frames``,
    the batch times (wall and process CPU, s) and the per-batch diagnostics (minus per-frame lists)."""
    W0, H0 = frames[0].image.shape[1], frames[0].image.shape[0]
    w, h = processing_size(W0, H0, resolution)
    per_frame: list[dict[str, float]] = []
    times: list[float] = []
    cpu: list[float] = []
    diags = []
    for s in batch_starts(len(frames), batch):
        fs = frames[s:s + batch]
        images = np.stack([resize_image(f.image, (w, h)) for f in fs])
        K = np.stack([resize_intrinsics(f.camera.K, (W0, H0), (w, h)) for f in fs])
        T = np.stack([f.T_world_cam for f in fs])
        gt = np.stack([resize_depth(f.depth_gt, (w, h)) for f in fs])  # type: ignore[arg-type]
        t0, c0 = time.perf_counter(), time.process_time()
        pred = model.predict(images, K, T)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        diags.append({k: v for k, v in pred.diagnostics.items() if isinstance(v, (int, float, str))})
        for j in range(len(fs)):
            m = _frame_metrics(pred.depth[j], pred.confidence[j], gt[j])
            m["batch_start"] = float(s)
            m["frame"] = float(s + j)
            per_frame.append(m)
    return {"grid": [w, h], "frames": per_frame, "batch_seconds": times, "batch_cpu_seconds": cpu,
            "diagnostics": diags}


def summarize(per_frame: list[dict[str, float]]) -> dict[str, float]:
    """Mean and worst (lowest share / highest error) over frames of every raw metric."""
    out: dict[str, float] = {}
    for k in ("kept", "rel2", "abs3cm", "medrel", "rel2_p25", "abs3cm_p25", "medrel_p25"):
        v = np.array([f[k] for f in per_frame], float)
        v = v[np.isfinite(v)]
        if not len(v):
            continue
        out[k] = float(v.mean())
        out[k + "_worst"] = float(v.max() if k.startswith("medrel") else v.min())
    return out


def pipeline_quality(frames: list[FrameRecord], work: Path, *, gt_stride: int = 2) -> dict[str, Any]:
    """Map ``frames`` (no depth, GT poses) with MVS through the service; precision / error / recall against
    the back-projected GT depth (3 cm, 2 cm voxels, 25th-percentile confidence filter)."""
    from scarf_service.bench.quality import map_frames
    from scarf_service.eval.recon import VOXEL_INDOOR, backproject_frames, recon_metrics, voxel_downsample

    run = map_frames(frames, work, {"batch_size": 6, "keyframe_selection": "all", "processing_resolution": 252,
                                    "depth_source": "mvs"}, name="mvs bench")
    D = np.stack([f.depth_gt for f in frames])  # type: ignore[misc]
    T = np.stack([f.T_world_cam_gt for f in frames])  # type: ignore[misc]
    G, _ = backproject_frames(D, frames[0].camera.K, T, stride=gt_stride)
    g = recon_metrics(run.points, voxel_downsample(G, VOXEL_INDOOR), threshold=0.03, confidence=run.confidence,
                      voxel=VOXEL_INDOOR, gt_voxel=None)
    return {"precision": g.precision, "error_cm": 100 * g.error, "recall": g.recall, "points": len(run.points),
            "submaps": len(run.submaps), "failed": run.failed, "seconds": run.seconds}


def bench_mvs(model_factory: Callable[[], DepthModel], *, raw: bool = True, pipeline: bool = False,
              seeds: tuple[int, ...] = (0, 1, 2), room_frames: int = 21, corridor_frames: int = 21,
              sevenscenes_frames: int = 26, scenes: tuple[str, ...] | None = None,
              pipeline_all_seeds: bool = False) -> dict[str, Any]:
    """Raw and/or pipeline figures per scene (``scene_sources``; ``scenes`` picks by kind or name). The
    pipeline runs on seed 0 of the synthetic kinds and on 7-Scenes (all seeds: ``pipeline_all_seeds``)."""
    limits = {"room": room_frames, "corridor": corridor_frames, "closeup": None, "7scenes": sevenscenes_frames}
    res: dict[str, Any] = {}
    for name, src in scene_sources(seeds).items():
        kind = name.split("-")[0]
        if scenes is not None and kind not in scenes and name not in scenes:
            continue
        frames = load_frames(src, limits[kind])
        entry: dict[str, Any] = {"source": src, "frames": len(frames)}
        if raw:
            r = raw_quality(model_factory(), frames)
            entry["raw"] = summarize(r["frames"])
            entry["raw_frames"] = r["frames"]
            entry["batch_seconds"] = r["batch_seconds"]
            entry["batch_cpu_seconds"] = r["batch_cpu_seconds"]
            entry["grid"] = r["grid"]
            entry["diagnostics"] = r["diagnostics"]
            rounded = {k: round(v, 3) for k, v in entry["raw"].items()}
            wall, cpu = np.median(r["batch_seconds"]), np.median(r["batch_cpu_seconds"])
            print(f"[mvs bench] {name} raw {json.dumps(rounded)} median batch {wall:.2f} s wall, {cpu:.2f} s CPU",
                  flush=True)
        if pipeline and kind != "closeup" and (kind == "7scenes" or name.endswith("-0") or pipeline_all_seeds):
            with tempfile.TemporaryDirectory() as d:
                entry["pipeline"] = pipeline_quality(frames, Path(d), gt_stride=4 if kind == "7scenes" else 2)
            print(f"[mvs bench] {name} pipeline {json.dumps(entry['pipeline'])}", flush=True)
        res[name] = entry
    return res


def _kind_rows(res: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Raw metrics per scene kind: mean over all frames of all seeds and the worst frame."""
    frames: dict[str, list[dict[str, float]]] = {}
    for name, e in res.items():
        if "raw_frames" in e:
            frames.setdefault(name.split("-")[0], []).extend(e["raw_frames"])
    return {k: {**summarize(v), "n_frames": float(len(v))} for k, v in frames.items()}


def _fmt_pipeline(p: dict | None) -> str:
    return "-" if p is None else f"{100 * p['precision']:.1f} % / {p['error_cm']:.2f} cm / {100 * p['recall']:.1f} %"


def markdown_table(before: dict[str, Any], after: dict[str, Any]) -> str:
    """Before/after markdown tables of two ``bench_mvs`` results: raw metrics per scene kind (mean / worst
    frame) and the pipeline figures per scene."""
    b, a = _kind_rows(before), _kind_rows(after)
    lines = ["| scene (frames) | kept | within 2 % | within 3 cm | median rel. error | within 2 %, above p25 |",
             "|---|---|---|---|---|---|"]

    def cell(r: dict[str, float], k: str, pct: bool = True) -> str:
        f = (lambda x: f"{100 * x:.1f}") if pct else (lambda x: f"{100 * x:.1f} %")
        return f"{f(r[k])} / {f(r[k + '_worst'])}" if k in r else "-"

    for kind in a:
        for label, r in (("before", b.get(kind, {})), ("after", a[kind])):
            lines.append(f"| {kind} ({int(r.get('n_frames', 0))}) {label} | {cell(r, 'kept')} | {cell(r, 'rel2')} | "
                         f"{cell(r, 'abs3cm')} | {cell(r, 'medrel', False)} | {cell(r, 'rel2_p25')} |")
    lines += ["", "| scene | before: precision / error / recall | after: precision / error / recall |", "|---|---|---|"]
    for name in after:
        pa, pb = after[name].get("pipeline"), before.get(name, {}).get("pipeline")
        if pa is not None:
            lines.append(f"| {name} ({after[name]['frames']} frames) | {_fmt_pipeline(pb)} | {_fmt_pipeline(pa)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="raw and pipeline quality of the MVS depth backend")
    ap.add_argument("--raw", action="store_true")
    ap.add_argument("--pipeline", action="store_true")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--pipeline-all-seeds", action="store_true")
    ap.add_argument("--scenes", default=None, help="comma list: room,corridor,closeup,7scenes (default all)")
    ap.add_argument("--frames", type=int, default=21, help="leading frames of the room and corridor")
    ap.add_argument("--frames-7scenes", type=int, default=26, help="leading frames of 7-Scenes")
    ap.add_argument("--registration", action="store_true",
                    help="only the 7-Scenes depth-to-colour registration check (registration_check)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--compare", nargs="+", type=Path, default=None, metavar="JSON",
                    help="print the before/after tables: BEFORE.json[,MORE] AFTER.json[,MORE] (no run)")
    args = ap.parse_args(argv)
    if args.compare:
        def merged(arg: Path) -> dict[str, Any]:
            out: dict[str, Any] = {}
            for p in str(arg).split(","):
                for k, v in json.loads(Path(p).read_text()).items():
                    out.setdefault(k, {}).update(v)
            return out

        print(markdown_table(merged(args.compare[0]), merged(args.compare[1])))
        return
    if args.registration:
        from scarf_service.bench.quality import SEVEN_SCENES_DIR

        reg = registration_check(Path(SEVEN_SCENES_DIR))
        print(json.dumps(reg, indent=1))
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(reg, indent=1))
        return
    from scarf_service.engine.depth.mvs import MVSDepth

    res = bench_mvs(lambda: MVSDepth(device="cpu"), raw=args.raw or not args.pipeline, pipeline=args.pipeline,
                    seeds=tuple(int(s) for s in args.seeds.split(",")), room_frames=args.frames,
                    corridor_frames=args.frames, sevenscenes_frames=args.frames_7scenes,
                    scenes=tuple(args.scenes.split(",")) if args.scenes else None,
                    pipeline_all_seeds=args.pipeline_all_seeds)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
