"""Reconstruction metrics as the paper defines them (precision, recall, reconstruction error) plus F1,
completion and chamfer, with the paper's preprocessing (25th-percentile confidence filter, voxel
downsampling: 2 cm indoor, 10 cm outdoor).

Definitions, with threshold τ (default 3 cm), reconstruction R and ground truth G (points, metres):
- precision = share of R within τ of G; recall = share of G within τ of R; F1 = harmonic mean;
- error (accuracy) = mean distance R -> G; completion = mean distance G -> R;
- chamfer = (error + completion) / 2 (symmetric L1 chamfer distance).

Nearest neighbours use ``scipy.spatial.cKDTree``; measured on this 2-core machine for 1M vs 1M
points: cKDTree build 0.41 s + query 1.2 s, Open3D tensor ``NearestNeighborSearch`` 0.52 s + 1.96 s,
Open3D ``compute_point_cloud_distance`` 4.1 s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from scarf_service.errors import InvalidInputError

DEFAULT_THRESHOLD = 0.03
DEFAULT_PERCENTILE = 25.0
VOXEL_INDOOR = 0.02
VOXEL_OUTDOOR = 0.10


@dataclass(frozen=True)
class ReconResult:
    """Reconstruction metrics (distances in metres, shares in [0, 1])."""

    precision: float
    recall: float
    f1: float
    error: float
    completion: float
    chamfer: float
    median_error: float
    threshold: float
    n_recon: int
    n_gt: int

    def to_dict(self) -> dict:
        return asdict(self)


def _points(p: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(p, np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InvalidInputError(f"{name} must be (N, 3) points, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} contains non-finite points")
    return a


def confidence_mask(confidence: np.ndarray, percentile: float = DEFAULT_PERCENTILE) -> np.ndarray:
    """Keep-mask (N,) bool: confidence strictly above the ``percentile`` of the non-zero confidences
    (zero confidence is always dropped; the paper's 25th-percentile filter)."""
    c = np.asarray(confidence, np.float64).reshape(-1)
    nz = c[c > 0]
    if len(nz) == 0:
        return np.zeros(len(c), bool)
    return c > np.percentile(nz, percentile)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean point of every occupied voxel of size ``voxel`` m: (N, 3) -> (M, 3) float64 (as Open3D's
    ``voxel_down_sample``; vectorized numpy)."""
    p = _points(points, "points")
    if voxel <= 0:
        raise InvalidInputError(f"voxel size must be > 0, got {voxel}")
    if len(p) == 0:
        return p
    keys = np.floor(p / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    lin = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inv, counts = np.unique(lin, return_inverse=True, return_counts=True)
    out = np.zeros((len(counts), 3))
    for k in range(3):
        out[:, k] = np.bincount(inv, weights=p[:, k], minlength=len(counts))
    return out / counts[:, None]


def preprocess(points: np.ndarray, confidence: np.ndarray | None = None, *,
               percentile: float | None = DEFAULT_PERCENTILE, voxel: float | None = VOXEL_INDOOR
               ) -> np.ndarray:
    """Confidence filter (when ``confidence`` (N,) is given and ``percentile`` is not None) then voxel
    downsampling (when ``voxel`` is not None): (N, 3) -> (M, 3)."""
    p = _points(points, "points")
    if confidence is not None and percentile is not None:
        c = np.asarray(confidence).reshape(-1)
        if len(c) != len(p):
            raise InvalidInputError(f"confidence must be ({len(p)},), got {c.shape}")
        p = p[confidence_mask(c, percentile)]
    if voxel is not None:
        p = voxel_downsample(p, voxel)
    return p


def nearest_distances(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Distance (N,) from every query point (N, 3) to its nearest reference point (M, 3); inf when M = 0."""
    q = _points(query, "query")
    r = _points(ref, "ref")
    if len(r) == 0:
        return np.full(len(q), np.inf)
    if len(q) == 0:
        return np.zeros(0)
    d, _ = cKDTree(r).query(q, k=1, workers=-1)
    return d


def recon_metrics(recon: np.ndarray, gt: np.ndarray, *, threshold: float = DEFAULT_THRESHOLD,
                  confidence: np.ndarray | None = None, percentile: float | None = DEFAULT_PERCENTILE,
                  voxel: float | None = VOXEL_INDOOR, gt_voxel: float | None = None) -> ReconResult:
    """Metrics of reconstructed points (N, 3) against GT surface points (M, 3), same frame, metres.

    ``confidence`` (N,) enables the percentile filter; ``voxel`` downsamples the reconstruction (None:
    off); ``gt_voxel`` downsamples the GT (default None: GT used as given). Empty inputs give zeros for
    shares and inf for distances.
    """
    if threshold <= 0:
        raise InvalidInputError(f"threshold must be > 0, got {threshold}")
    R = preprocess(recon, confidence, percentile=percentile, voxel=voxel)
    G = preprocess(gt, None, voxel=gt_voxel)
    if len(R) == 0 or len(G) == 0:
        return ReconResult(0.0, 0.0, 0.0, float("inf"), float("inf"), float("inf"), float("inf"), threshold,
                           len(R), len(G))
    d_rg = nearest_distances(R, G)
    d_gr = nearest_distances(G, R)
    prec = float(np.mean(d_rg < threshold))
    rec = float(np.mean(d_gr < threshold))
    f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    err, comp = float(d_rg.mean()), float(d_gr.mean())
    return ReconResult(precision=prec, recall=rec, f1=float(f1), error=err, completion=comp,
                       chamfer=0.5 * (err + comp), median_error=float(np.median(d_rg)), threshold=threshold,
                       n_recon=len(R), n_gt=len(G))


def backproject_frames(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, *, stride: int = 1,
                       max_depth: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """GT point samples from depth maps: depth (N, H, W) metres (0 invalid), K (3, 3) or (N, 3, 3),
    poses (N, 4, 4) -> (world points (P, 3) float64, frame index (P,) int64). ``stride`` keeps every
    stride-th pixel row and column. Useful for real data (sensor depth + GT poses) and per-chunk GT."""
    D = np.asarray(depth, np.float64)
    if D.ndim != 3:
        raise InvalidInputError(f"depth must be (N, H, W), got {D.shape}")
    n, H, W = D.shape
    Ks = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3))
    T = np.asarray(T_world_cam, np.float64)
    if T.shape != (n, 4, 4):
        raise InvalidInputError(f"poses must be ({n}, 4, 4), got {T.shape}")
    v, u = np.mgrid[0:H:stride, 0:W:stride].astype(np.float64)
    z = D[:, ::stride, ::stride]
    x = (u - Ks[:, 0, 2, None, None]) / Ks[:, 0, 0, None, None] * z
    y = (v - Ks[:, 1, 2, None, None]) / Ks[:, 1, 1, None, None] * z
    pc = np.stack([x, y, z], -1).reshape(n, -1, 3)
    pw = np.einsum("nij,npj->npi", T[:, :3, :3], pc) + T[:, None, :3, 3]
    ok = z.reshape(n, -1) > 0
    if max_depth is not None:
        ok &= z.reshape(n, -1) <= max_depth
    fid = np.broadcast_to(np.arange(n)[:, None], ok.shape)
    return pw[ok], fid[ok].astype(np.int64)
