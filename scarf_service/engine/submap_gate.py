"""The metric check of a submap-scale correction: does the submap's own depth agree better with its SLAM poses at
the new scale than at the old one?

Submap opt (``engine.submap_scale``) sees a submap only through its links: the overlap frame it shares with its
neighbours and loop matches. In a chain those links can always be satisfied by moving either end, so a submap whose
scale was right is pulled toward a neighbour's error as readily as a wrong one is corrected. What decides between the
two is metric: a submap's depth scaled by ``s`` and transferred between its own frames with their (metric) SLAM poses
is consistent only at the right ``s`` (the baselines do not scale). ``TransferCost`` measures that consistency as a
function of ``s``; ``significant_rise`` says whether a new scale makes it worse by more than the noise of the
measurement (paired, per frame pair), so that submaps whose frames carry no metric scale (a rotating camera: no
baseline) are not refused on noise.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from scarf_service.engine.types import Submap
from scarf_service.errors import InvalidInputError

#: Source pixels sampled per frame (deterministic in the seed).
TRANSFER_POINTS = 1500
#: Relative depth residuals are truncated here (occlusions, gross depth errors count as a constant).
TRANSFER_TRUNCATE = 0.05
#: A new scale is refused where it raises the transfer cost by more than this many standard errors (over the
#: frame pairs' mean rises).
RISE_Z = 2.0
#: Only a move of a submap's scale smaller than this many of its solve's standard deviations (its own prior and
#: its links' information) is put to the check: a larger one is what the links measured, whatever the transfers say
#: (an affine depth error biases the transfers' own optimum by several percent).
MAX_MOVE_SIGMAS = 1.0
#: Fewer frame pairs with valid transfers than this: no verdict (the scale is accepted).
MIN_PAIRS = 3


@dataclass
class TransferCost:
    """Pose-anchored transfers between one submap's own frames, evaluated at a common scale ``s`` of its depth.

    For M sampled transfers (source pixel of frame i with depth d_i, into frame j): ``rp`` (3, M) is the
    source point ``d_i K_i^-1 u`` rotated into camera j (metres at s = 1), ``t`` (3, M) the translation of
    ``T_cam_j_cam_i`` (metres; does not scale), ``target`` (M,) the frame j, ``pair`` (M,) the index of the pair
    (i, j). ``depth`` (N, h, w) and ``K`` (N, 3, 3): the submap's stored depth (scale 1) and intrinsics.
    """

    rp: np.ndarray
    t: np.ndarray
    target: np.ndarray
    pair: np.ndarray
    n_pairs: int
    depth: np.ndarray
    K: np.ndarray

    def per_pair(self, scales: np.ndarray) -> np.ndarray:
        """Mean truncated relative residual (P, L) per frame pair at each of the scales (L,); transfers must be
        valid at every scale (the comparison is paired); NaN for a pair with none."""
        s = np.asarray(scales, np.float64).reshape(-1, 1)
        _, h, w = self.depth.shape
        X = s[:, None, :] * self.rp[None] + self.t[None]  # (L, 3, M)
        z = X[:, 2]
        Kt = self.K[self.target]  # (M, 3, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(Kt[:, 0, 0] * X[:, 0] / z + Kt[:, 0, 2])
            v = np.rint(Kt[:, 1, 1] * X[:, 1] / z + Kt[:, 1, 2])
        ok = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ui = np.where(ok, u, 0).astype(np.int64)
        vi = np.where(ok, v, 0).astype(np.int64)
        d = self.depth.reshape(-1)[(self.target * h + vi) * w + ui]  # (L, M)
        ok &= d > 0
        ok = ok.all(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.minimum(np.abs(z[:, ok] / (s * d[:, ok]) - 1.0), TRANSFER_TRUNCATE)
        pair = self.pair[ok]
        cnt = np.bincount(pair, minlength=self.n_pairs).astype(np.float64)
        sums = np.stack([np.bincount(pair, weights=row, minlength=self.n_pairs) for row in r], axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return sums / cnt[:, None]

    def __call__(self, scales: np.ndarray) -> np.ndarray:
        """Mean truncated relative residual (L,) over the pairs, at each of the scales (L,)."""
        return np.nanmean(self.per_pair(scales), axis=0)

    def significant_rise(self, old: float, new: float, z: float = RISE_Z) -> tuple[bool, float]:
        """Whether scale ``new`` raises the cost over ``old`` by more than ``z`` standard errors of the frame
        pairs' mean rise. -> (refuse, the mean rise in units of its standard error; 0 without a verdict)."""
        pp = self.per_pair(np.array([old, new]))
        ok = np.all(np.isfinite(pp), axis=1)
        if ok.sum() < MIN_PAIRS:
            return False, 0.0
        diff = pp[ok, 1] - pp[ok, 0]
        se = float(np.std(diff, ddof=1)) / np.sqrt(len(diff))
        mean = float(np.mean(diff))
        if se <= 0:
            return mean > 0, float("inf") if mean > 0 else 0.0
        return mean > z * se, mean / se


def transfer_cost(sub: Submap, *, points: int = TRANSFER_POINTS, seed: int = 0) -> TransferCost | None:
    """The ``TransferCost`` of a submap from its stored depth (N, h, w), intrinsics (N, 3, 3) and build poses
    ``T_world_cam`` (N, 4, 4): every ordered pair of its frames, ``points`` random valid pixels per source frame.
    None when the submap has fewer than 2 frames with depth."""
    D = np.asarray(sub.depth, np.float64)
    K = np.asarray(sub.K, np.float64)
    T = np.asarray(sub.T_world_cam, np.float64)
    if D.ndim != 3 or K.shape != (len(D), 3, 3) or T.shape != (len(D), 4, 4):
        raise InvalidInputError(f"submap {sub.submap_id}: depth (N, h, w), K (N, 3, 3), T_world_cam (N, 4, 4) "
                                f"expected, got {D.shape}, {K.shape}, {T.shape}")
    n = len(D)
    rng = np.random.default_rng(seed)
    T_inv = np.linalg.inv(T)
    rps, ts, tgt, prs = [], [], [], []
    n_pairs = 0
    for i in range(n):  # a loop over the submap's frames and their pairs, vectorized over pixels
        v, u = np.nonzero(D[i] > 0)
        if len(v) == 0:
            continue
        sel = rng.choice(len(v), size=min(points, len(v)), replace=False)
        v, u = v[sel], u[sel]
        P = np.stack([(u - K[i, 0, 2]) / K[i, 0, 0], (v - K[i, 1, 2]) / K[i, 1, 1], np.ones(len(u))]) * D[i, v, u]
        for j in range(n):
            if j == i or not (D[j] > 0).any():
                continue
            Tji = T_inv[j] @ T[i]
            rps.append(Tji[:3, :3] @ P)
            ts.append(np.repeat(Tji[:3, 3:4], len(u), axis=1))
            tgt.append(np.full(len(u), j, np.int64))
            prs.append(np.full(len(u), n_pairs, np.int64))
            n_pairs += 1
    if n_pairs == 0:
        return None
    return TransferCost(np.concatenate(rps, axis=1), np.concatenate(ts, axis=1), np.concatenate(tgt),
                        np.concatenate(prs), n_pairs, D, K)


def metric_cost_provider(subs: Mapping[str, Submap]) -> Callable[[str], TransferCost | None]:
    """submap id -> its ``TransferCost`` (built on first request, then kept) for
    ``optimize_submap_scales(metric_cost=...)``; None for an id not in ``subs`` or a submap without two frames."""
    cache: dict[str, TransferCost | None] = {}

    def get(sid: str) -> TransferCost | None:
        if sid not in cache:
            cache[sid] = transfer_cost(subs[sid]) if sid in subs else None
        return cache[sid]

    return get
