"""Absolute trajectory error (ATE) after Umeyama alignment, SE(3) or Sim(3) — as ``evo_ape -a [-s]``.

The estimated camera centres are aligned to the ground-truth centres by ``geometry.align.umeyama``
(rigid, or with scale), then the per-pose error is the Euclidean distance between aligned estimated and
GT positions (evo's ``PoseRelation.translation_part``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.align import Sim3Result, umeyama


@dataclass(frozen=True)
class AteResult:
    """ATE statistics in metres. ``errors`` (N,): per-pose position error after alignment;
    ``alignment``: the Sim(3) mapping estimated positions onto GT (``s = 1`` for SE(3));
    ``T_aligned`` (N, 4, 4): the aligned estimated poses (rotation ``R·R_est``, position ``s R p + t``)."""

    rmse: float
    mean: float
    median: float
    max: float
    min: float
    std: float
    errors: np.ndarray
    alignment: Sim3Result
    T_aligned: np.ndarray
    with_scale: bool

    def to_dict(self) -> dict:
        return {"rmse": self.rmse, "mean": self.mean, "median": self.median, "max": self.max, "min": self.min,
                "std": self.std, "n": len(self.errors), "with_scale": self.with_scale,
                "scale": self.alignment.s, "R": self.alignment.R.tolist(), "t": self.alignment.t.tolist()}


def apply_sim3_to_poses(S: Sim3Result, T: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) moved by a Sim(3): rotation ``R @ R_i``, position ``s R p_i + t`` (stays rigid)."""
    T = np.asarray(T, np.float64)
    out = T.copy()
    out[:, :3, :3] = S.R @ T[:, :3, :3]
    out[:, :3, 3] = S.apply(T[:, :3, 3])
    return out


def ate(T_est: np.ndarray, T_gt: np.ndarray, *, with_scale: bool = False, align: bool = True) -> AteResult:
    """ATE of estimated poses (N, 4, 4) against GT poses (N, 4, 4) (same order; associate first with
    ``associate_by_time``). ``with_scale``: Sim(3) instead of SE(3) alignment; ``align=False``: raw."""
    Te = np.asarray(T_est, np.float64)
    Tg = np.asarray(T_gt, np.float64)
    if Te.ndim != 3 or Te.shape[1:] != (4, 4) or Te.shape != Tg.shape:
        raise InvalidInputError(
            f"ate needs two pose arrays of one shape (N, 4, 4), got {Te.shape} and {Tg.shape}")
    if not (np.all(np.isfinite(Te)) and np.all(np.isfinite(Tg))):
        raise GeometryError("ate: poses contain non-finite values")
    if align:
        S = umeyama(Te[:, :3, 3], Tg[:, :3, 3], with_scale=with_scale)
    else:
        if len(Te) == 0:
            raise InvalidInputError("ate needs at least one pose")
        S = Sim3Result(s=1.0, R=np.eye(3), t=np.zeros(3))
    Ta = apply_sim3_to_poses(S, Te)
    e = np.linalg.norm(Ta[:, :3, 3] - Tg[:, :3, 3], axis=1)
    return AteResult(rmse=float(np.sqrt(np.mean(e**2))), mean=float(e.mean()), median=float(np.median(e)),
                     max=float(e.max()), min=float(e.min()), std=float(e.std()), errors=e, alignment=S,
                     T_aligned=Ta, with_scale=with_scale)


def associate_by_time(ts_a: np.ndarray, ts_b: np.ndarray, max_dt: float = 0.02
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of indices (ia (K,), ib (K,)) matching each time of ``ts_a`` to the nearest time of ``ts_b``
    within ``max_dt`` seconds (each ``b`` used at most once, the closest pair wins)."""
    a = np.asarray(ts_a, np.float64)
    b = np.asarray(ts_b, np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ob = np.argsort(b)
    bs = b[ob]
    j = np.clip(np.searchsorted(bs, a), 1, max(len(bs) - 1, 1))
    j0 = np.clip(j - 1, 0, len(bs) - 1)
    j1 = np.clip(j, 0, len(bs) - 1)
    best = np.where(np.abs(bs[j0] - a) <= np.abs(bs[j1] - a), j0, j1)
    dt = np.abs(bs[best] - a)
    ia = np.flatnonzero(dt <= max_dt)
    ib = ob[best[ia]]
    order = np.argsort(dt[ia], kind="stable")  # closest first; keep first use of each b
    _, first = np.unique(ib[order], return_index=True)
    keep = np.sort(order[first])
    return ia[keep], ib[keep]
