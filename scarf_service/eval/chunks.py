"""Chunk-wise and global reconstruction evaluation (the paper's protocol).

Chunks: the trajectory is cut into pieces of ``chunk_length`` metres (default 10) of *ground-truth*
travel: frame i belongs to chunk ``floor(d_i / L)`` with ``d_i`` the cumulative GT path length at frame
i. Remainder: a last chunk shorter than ``min_fraction · L`` (default 0.5) is merged into the previous
one; otherwise it stays a chunk of its own (25 m -> 10 / 10 / 5 m; 22 m -> 10 / 12 m).

Per chunk: Sim(3) (Umeyama) alignment of the chunk's estimated camera centres to GT (collinear
centres: rotation from the chordal mean of ``R_gt R_est^T``, then scale and translation by least
squares), the chunk's points moved along, refinement by Open3D point-to-point ICP (max correspondence
distance ``icp_max_distance``, default 5 cm), then ``recon_metrics``. The mean of each metric over
chunks is reported. Before ICP the aligned points are voxel-downsampled (``voxel``, 2 cm) and so is
the GT (``gt_voxel="same"``: the same voxel; None: GT as given); ICP uses at most ``ICP_MAX_POINTS``
of them. The confidence filter (``percentile`` of ``confidence``) runs once, over all points.

Which points belong to a chunk: the caller passes ``frame_index`` (P,), the index (into the pose
arrays) of the frame that produced each reconstructed point (for a fused submap point, e.g. the
anchor frame or the first observing frame). The chunk's GT points: those with ``gt_frame_index`` in
the chunk when given (e.g. from ``recon.backproject_frames``: recommended), else the GT points inside
the aligned chunk points' bounding box grown by ``crop_margin`` (default 0.1 m) — coarse: a camera
looking down a long corridor or across a loop gets GT that other chunks saw, which lowers recall.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.eval.recon import (
    DEFAULT_PERCENTILE,
    DEFAULT_THRESHOLD,
    VOXEL_INDOOR,
    ReconResult,
    confidence_mask,
    recon_metrics,
    voxel_downsample,
)
from scarf_service.geometry.align import Sim3Result, umeyama

METRIC_KEYS = ("precision", "recall", "f1", "error", "completion", "chamfer")
#: ``gt_voxel`` value meaning "downsample the GT with the reconstruction's ``voxel``".
SAME_AS_VOXEL = "same"
#: ICP runs on at most this many (voxelized) reconstruction points (a random, seeded subset).
ICP_MAX_POINTS = 50_000


@dataclass(frozen=True)
class Chunk:
    """Frames ``frames`` (K,) (indices into the pose arrays) covering GT travel [start_m, end_m)."""

    index: int
    frames: np.ndarray
    start_m: float
    end_m: float

    @property
    def length_m(self) -> float:
        return self.end_m - self.start_m


@dataclass
class ChunkResult:
    """One chunk: metrics, the Sim(3) alignment (est -> GT) and the ICP correction (4, 4) applied after."""

    chunk: Chunk
    metrics: ReconResult
    alignment: Sim3Result
    icp: np.ndarray
    icp_fitness: float

    def to_dict(self) -> dict:
        return {"index": self.chunk.index, "start_m": self.chunk.start_m, "end_m": self.chunk.end_m,
                "frames": len(self.chunk.frames), "scale": self.alignment.s, "icp_fitness": self.icp_fitness,
                **self.metrics.to_dict()}


@dataclass
class ChunkEvaluation:
    """Per-chunk results, their mean (over chunks with points) and the global evaluation."""

    chunks: list[ChunkResult]
    mean: dict[str, float]
    global_result: ReconResult | None = None
    global_alignment: Sim3Result | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"mean": self.mean, "chunks": [c.to_dict() for c in self.chunks],
                "global": None if self.global_result is None else self.global_result.to_dict()}


def split_chunks(T_gt: np.ndarray, chunk_length: float = 10.0, min_fraction: float = 0.5) -> list[Chunk]:
    """Cut GT poses (N, 4, 4) into chunks of ``chunk_length`` m of GT travel (see the module docstring)."""
    T = np.asarray(T_gt, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise InvalidInputError(f"split_chunks needs GT poses (N, 4, 4), got {T.shape}")
    if chunk_length <= 0:
        raise InvalidInputError(f"chunk_length must be > 0, got {chunk_length}")
    p = T[:, :3, 3]
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    total = float(d[-1])
    k = np.floor(d / chunk_length + 1e-9).astype(np.int64)
    n_full = int(np.floor(total / chunk_length + 1e-9))
    rem = total - n_full * chunk_length
    # the frame exactly at the end of the last full chunk has its own id n_full; fold it in when no remainder
    if rem < min_fraction * chunk_length and n_full > 0:
        k = np.minimum(k, n_full - 1)
    ids = np.unique(k)
    chunks = []
    for j, c in enumerate(ids):
        frames = np.flatnonzero(k == c)
        start = c * chunk_length
        end = total if c == ids[-1] else (c + 1) * chunk_length
        chunks.append(Chunk(index=j, frames=frames, start_m=float(start), end_m=float(end)))
    return chunks


def align_trajectory(T_est: np.ndarray, T_gt: np.ndarray, with_scale: bool = True) -> Sim3Result:
    """Sim(3) (or SE(3)) mapping estimated camera centres onto GT: Umeyama, or for collinear / too few
    centres the rotation from the chordal mean of ``R_gt R_est^T`` and least-squares scale/translation."""
    Te = np.asarray(T_est, np.float64)
    Tg = np.asarray(T_gt, np.float64)
    try:
        return umeyama(Te[:, :3, 3], Tg[:, :3, 3], with_scale=with_scale)
    except GeometryError:
        pass
    M = np.einsum("nij,nkj->ik", Tg[:, :3, :3], Te[:, :3, :3])  # Σ R_gt R_est^T
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    x, y = Te[:, :3, 3], Tg[:, :3, 3]
    mx, my = x.mean(0), y.mean(0)
    xr = (x - mx) @ R.T
    den = float(np.sum(xr * xr))
    s = float(np.sum(xr * (y - my)) / den) if with_scale and den > 1e-12 else 1.0
    if not s > 0:
        raise GeometryError(f"trajectory alignment: non-positive scale {s:.3g}")
    return Sim3Result(s=s, R=R, t=my - s * R @ mx)


def icp_refine(source: np.ndarray, target: np.ndarray, max_distance: float, iterations: int = 30
               ) -> tuple[np.ndarray, float]:
    """Open3D point-to-point ICP of ``source`` (N, 3) onto ``target`` (M, 3) -> (rigid (4, 4), fitness)."""
    import open3d as o3d

    if len(source) < 3 or len(target) < 3:
        return np.eye(4), 0.0
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(source, np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, np.float64)))
    res = reg.registration_icp(src, tgt, max_distance, np.eye(4), reg.TransformationEstimationPointToPoint(),
                               reg.ICPConvergenceCriteria(max_iteration=iterations))
    return np.asarray(res.transformation), float(res.fitness)


def _evaluate_set(points: np.ndarray, gt: np.ndarray, S: Sim3Result, *, icp: bool, icp_max_distance: float,
                  threshold: float, voxel: float | None, gt_voxel: float | str | None, crop_margin: float | None
                  ) -> tuple[ReconResult, np.ndarray, float]:
    """Align, crop, voxelize (both sides), ICP on a subsample, metrics."""
    p = S.apply(points)
    if crop_margin is not None and len(p):
        lo, hi = p.min(0) - crop_margin, p.max(0) + crop_margin
        gt = gt[np.all((gt >= lo) & (gt <= hi), axis=1)]
    if voxel and len(p):
        p = voxel_downsample(p, voxel)
    gv = voxel if gt_voxel == SAME_AS_VOXEL else gt_voxel
    if gv and len(gt):
        gt = voxel_downsample(gt, float(gv))
    M, fit = np.eye(4), 0.0
    if icp and len(p) >= 3 and len(gt) >= 3:
        src = p
        if len(src) > ICP_MAX_POINTS:
            src = src[np.random.default_rng(0).choice(len(src), ICP_MAX_POINTS, replace=False)]
        M, fit = icp_refine(src, gt, icp_max_distance)
        p = p @ M[:3, :3].T + M[:3, 3]
    res = recon_metrics(p, gt, threshold=threshold, percentile=None, voxel=None, gt_voxel=None)
    return res, M, fit


def evaluate_chunks(points: np.ndarray, frame_index: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray,
                    gt_points: np.ndarray, *, gt_frame_index: np.ndarray | None = None,
                    confidence: np.ndarray | None = None, chunk_length: float = 10.0,
                    min_fraction: float = 0.5,
                    threshold: float = DEFAULT_THRESHOLD, percentile: float | None = DEFAULT_PERCENTILE,
                    voxel: float | None = VOXEL_INDOOR, gt_voxel: float | str | None = SAME_AS_VOXEL, icp: bool = True,
                    icp_max_distance: float = 0.05, with_scale: bool = True, crop_margin: float = 0.1,
                    include_global: bool = True) -> ChunkEvaluation:
    """Chunk-wise evaluation (module docstring). ``points`` (P, 3) in the estimate's world frame,
    ``frame_index`` (P,) int, ``T_est``/``T_gt`` (N, 4, 4), ``gt_points`` (M, 3) GT world frame,
    ``confidence`` (P,) for the percentile filter (applied once, over all points)."""
    P = np.asarray(points, np.float64)
    fi = np.asarray(frame_index).reshape(-1)
    Te, Tg = np.asarray(T_est, np.float64), np.asarray(T_gt, np.float64)
    G = np.asarray(gt_points, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(fi) != len(P):
        raise InvalidInputError(
            f"points (P, 3) and frame_index (P,) must agree, got {P.shape} and {fi.shape}")
    if Te.shape != Tg.shape or Te.ndim != 3:
        raise InvalidInputError(f"T_est and T_gt must both be (N, 4, 4), got {Te.shape} and {Tg.shape}")
    if len(fi) and (fi.min() < 0 or fi.max() >= len(Te)):
        raise InvalidInputError(f"frame_index values must lie in [0, {len(Te)})")
    gfi = None if gt_frame_index is None else np.asarray(gt_frame_index).reshape(-1)
    if gfi is not None and len(gfi) != len(G):
        raise InvalidInputError(f"gt_frame_index must be ({len(G)},), got {gfi.shape}")
    if confidence is not None and percentile is not None:
        keep = confidence_mask(confidence, percentile)
        P, fi = P[keep], fi[keep]
    results = []
    for ch in split_chunks(Tg, chunk_length, min_fraction):
        f = ch.frames
        S = align_trajectory(Te[f], Tg[f], with_scale=with_scale)
        sel = np.isin(fi, f)
        if gfi is not None:
            g, margin = G[np.isin(gfi, f)], None
        else:
            g, margin = G, crop_margin
        m, M, fit = _evaluate_set(P[sel], g, S, icp=icp, icp_max_distance=icp_max_distance,
                                  threshold=threshold, voxel=voxel, gt_voxel=gt_voxel, crop_margin=margin)
        results.append(ChunkResult(chunk=ch, metrics=m, alignment=S, icp=M, icp_fitness=fit))
    scored = [r for r in results if r.metrics.n_recon > 0 and r.metrics.n_gt > 0]
    mean = {k: float(np.mean([getattr(r.metrics, k) for r in scored])) if scored else float("nan")
            for k in METRIC_KEYS}
    ev = ChunkEvaluation(chunks=results, mean=mean)
    if include_global:
        ev.global_result, ev.global_alignment = evaluate_global(
            P, Te, Tg, G, threshold=threshold, voxel=voxel, gt_voxel=gt_voxel, icp=icp,
            icp_max_distance=icp_max_distance, with_scale=with_scale)
    return ev


def evaluate_global(points: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray, gt_points: np.ndarray, *,
                    confidence: np.ndarray | None = None, threshold: float = DEFAULT_THRESHOLD,
                    percentile: float | None = DEFAULT_PERCENTILE, voxel: float | None = VOXEL_INDOOR,
                    gt_voxel: float | str | None = SAME_AS_VOXEL, icp: bool = True, icp_max_distance: float = 0.05,
                    with_scale: bool = True) -> tuple[ReconResult, Sim3Result]:
    """The whole map at once: one Sim(3) (or SE(3)) of all estimated centres to GT, optional ICP,
    metrics against all GT points. Returns (metrics, alignment)."""
    P = np.asarray(points, np.float64)
    if confidence is not None and percentile is not None:
        P = P[confidence_mask(confidence, percentile)]
    S = align_trajectory(T_est, T_gt, with_scale=with_scale)
    res, _, _ = _evaluate_set(P, np.asarray(gt_points, np.float64), S, icp=icp,
                              icp_max_distance=icp_max_distance, threshold=threshold, voxel=voxel,
                              gt_voxel=gt_voxel, crop_margin=None)
    return res, S
