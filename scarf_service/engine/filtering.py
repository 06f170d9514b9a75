"""Confidence and range filtering of predicted depth, and back-projection of the kept pixels (method step 4).

Shapes: a submap is ``N`` frames of ``(h, w)`` pixels. Depth is z-depth in metres (camera frame, OpenCV
axes); confidence is unitless, higher is better, 0 = no prediction.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from scarf_service.engine.consistency import (
    DepthTransfer,
    consistency_tolerance,
    neighbour_transfers,
    sample_stride,
)
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.projection import pixel_grid
from scarf_service.geometry.se3 import validate_pose

DEFAULT_CONFIDENCE_PERCENTILE = 25.0
#: Candidate cuts (percentiles of the positive confidences) of the adaptive filter, finest at the bottom:
#: the slices between consecutive cuts are tested one after another from the lowest.
ADAPTIVE_CUTS: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0)
#: A slice is cut when its inconsistency rate is at least this many times the rate of the upper half ...
ADAPTIVE_RATE_RATIO = 1.5
#: ... and above it by at least this many binomial standard errors of the slice (a difference, not chance) ...
ADAPTIVE_RATE_SIGMAS = 3.0
#: ... or when its median deviation from the other views is at least this many times the upper half's (a
#: confidence that ranks noise levels: heteroscedastic depth, matching cost).
ADAPTIVE_NOISE_RATIO = 1.3
#: Fewest transferred pixels a slice needs to be judged (a smaller slice joins the next one).
ADAPTIVE_MIN_SAMPLES = 100


def _check_stack(name: str, a: np.ndarray) -> None:
    if a.ndim != 3:
        raise InvalidInputError(f"{name} must have shape (N, h, w), got {a.shape}")


def confidence_threshold(confidence: np.ndarray, percentile: float) -> float:
    """The ``percentile`` (0-100) of the positive, finite values of ``confidence`` ``(N, h, w)``.

    Pooled over the whole submap. ``percentile <= 0`` returns 0.0 (keep every positive confidence), and
    so does a percentile that reaches the largest value (constant, uninformative confidence); no
    positive finite value at all returns ``inf`` (nothing passes ``confidence > threshold``).
    """
    c = np.asarray(confidence)
    _check_stack("confidence", c)
    if not 0.0 <= float(percentile) < 100.0:
        raise InvalidInputError(f"percentile must be in [0, 100), got {percentile}")
    if percentile <= 0.0:
        return 0.0
    with np.errstate(invalid="ignore"):
        vals = c[(c > 0) & (c < np.inf)]  # positive and finite (NaN fails both comparisons)
    if vals.size == 0:
        return float("inf")
    # np.percentile's default (linear) rule, via one partition instead of its slower general path
    pos = float(percentile) / 100.0 * (vals.size - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, vals.size - 1)
    part = np.partition(vals, lo)  # one selection (a list of kth is several times slower)
    vlo = float(part[lo])
    vhi = float(part[lo + 1:].min()) if hi != lo else vlo
    thr = vlo + (pos - lo) * (vhi - vlo)
    if thr >= float(vals.max()):
        # uninformative confidence (e.g. uploaded depth without confidence: all 1): nothing to rank by,
        # so the percentile filter keeps every positive value instead of dropping them all
        return 0.0
    return thr


def adaptive_confidence_threshold(confidence: np.ndarray, transfers: list[DepthTransfer]) -> tuple[float, dict]:
    """A confidence threshold chosen by what the confidence says about the depth's own consistency.

    confidence ``(N, h, w)``; transfers: cross-view depth transfers of the submap (``engine.consistency``), each
    transferred pixel with its deviation ``|rho - median|`` from the other view and tagged inconsistent beyond
    ``consistency_tolerance``. The positive confidences are cut into slices at ``ADAPTIVE_CUTS`` percentiles;
    going up from the lowest, a slice is dropped while it is clearly worse than the pixels above the median
    confidence: an inconsistency rate at least ``ADAPTIVE_RATE_RATIO`` times theirs and ``ADAPTIVE_RATE_SIGMAS``
    binomial standard errors above it (gross errors), or a median deviation at least ``ADAPTIVE_NOISE_RATIO``
    times theirs (noisier depth). The first slice that is not worse stops the cut. So an uninformative
    confidence (constant, or unrelated to the error) cuts nothing, a confidence that flags a few bad pixels cuts
    those few, and an informative one cuts as deep as it separates (at most the median). Returns (threshold: keep
    ``confidence > threshold``, report dict).
    """
    c = np.asarray(confidence)
    report: dict = {"mode": "adaptive", "cut_percentile": 0.0, "samples": 0}
    if not transfers:
        report["reason"] = "no overlapping frames"
        return 0.0, report
    tol = consistency_tolerance(transfers)
    conf_s = np.concatenate([c[t.i].reshape(-1)[t.flat_i] for t in transfers]).astype(np.float64)
    dev_s = np.concatenate([t.deviation() for t in transfers])
    report.update(samples=len(conf_s), tolerance=tol)
    if len(conf_s) < 4 * ADAPTIVE_MIN_SAMPLES:
        report["reason"] = "too few transferred pixels to judge the confidence"
        return 0.0, report
    # the transferred pixels are a regular subsample of the valid ones: their confidences stand for all
    order = np.argsort(conf_s, kind="stable")
    cs, ds = conf_s[order], dev_s[order]
    bad_cum = np.concatenate([[0], np.cumsum(ds > tol)])
    cuts = np.percentile(cs, ADAPTIVE_CUTS)
    ends = np.searchsorted(cs, cuts, side="right")
    top = int(np.searchsorted(cs, np.median(cs), side="right"))
    if len(cs) - top < ADAPTIVE_MIN_SAMPLES:
        top = 0
    base = float((bad_cum[-1] - bad_cum[top]) / (len(cs) - top))
    base_dev = float(np.median(ds[top:]))
    report.update(inconsistent_upper_half=base, deviation_upper_half=base_dev)
    thr, start, slices = 0.0, 0, []
    for q, hi, end in zip(ADAPTIVE_CUTS, cuts, ends, strict=True):
        if end - start < ADAPTIVE_MIN_SAMPLES:
            continue  # too few pixels (or tied confidences): the slice joins the next one
        rate = float((bad_cum[end] - bad_cum[start]) / (end - start))
        dev = float(np.median(ds[start:end]))
        slices.append({"percentile": q, "threshold": float(hi), "inconsistent": rate, "deviation": dev,
                       "samples": int(end - start)})
        se = np.sqrt(max(base * (1.0 - base), 1e-4) / (end - start))
        gross = rate >= ADAPTIVE_RATE_RATIO * base and rate - base >= ADAPTIVE_RATE_SIGMAS * se
        noisier = dev >= ADAPTIVE_NOISE_RATIO * base_dev
        if not (gross or noisier):
            break
        thr, start = float(hi), int(end)
        report["cut_percentile"] = q
    report["slices"] = slices
    if thr >= float(cs[-1]):
        thr = 0.0
    return thr, report


SPECKLE_LOG_TOL = 0.05
"""Neighbouring depths agree when their log ratio is within this (5 %: far above noise and the per-pixel change
of a surface seen at 80 degrees incidence at processing resolution, far below a gross error)."""
SPECKLE_MIN_AGREE = 2
"""A pixel with at least 4 valid 8-neighbours is an isolated speckle when fewer than this many agree with it."""


def speckles(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Isolated depth values ``(N, h, w)`` bool: valid pixels with at least 4 valid 8-neighbours of which fewer
    than ``SPECKLE_MIN_AGREE`` are within ``SPECKLE_LOG_TOL`` (log ratio) of them. Scattered gross errors of a
    depth source (which its confidence may not flag) are such pixels; a surface, even at a depth edge, is not.
    Each speckle would become a voxel of its own in the map. Vectorized over the 8 neighbour shifts."""
    n, h, w = depth.shape
    logd = np.zeros((n, h + 2, w + 2), np.float32)
    ok = np.zeros((n, h + 2, w + 2), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        logd[:, 1:-1, 1:-1] = np.where(valid, np.log(np.where(valid, depth, 1.0)), 0.0)
    ok[:, 1:-1, 1:-1] = valid
    centre = logd[:, 1:-1, 1:-1]
    n_valid = np.zeros((n, h, w), np.int8)
    n_agree = np.zeros((n, h, w), np.int8)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv == 0 and du == 0:
                continue
            nb_ok = ok[:, 1 + dv:h + 1 + dv, 1 + du:w + 1 + du]
            nb = logd[:, 1 + dv:h + 1 + dv, 1 + du:w + 1 + du]
            n_valid += nb_ok
            n_agree += nb_ok & (np.abs(nb - centre) <= SPECKLE_LOG_TOL)
    return valid & (n_valid >= 4) & (n_agree < SPECKLE_MIN_AGREE)


def filter_depth(depth: np.ndarray, confidence: np.ndarray, *,
                 percentile: float | None = DEFAULT_CONFIDENCE_PERCENTILE, d_max: float | None = None,
                 sky: np.ndarray | None = None, K: np.ndarray | None = None,
                 T_world_cam: np.ndarray | None = None, report: dict | None = None,
                 drop_speckles: bool = False) -> np.ndarray:
    """Pixels to keep ``(N, h, w)`` bool.

    Drops: confidence at or below the submap's threshold, depth <= 0, depth > ``d_max`` (metres, when
    given), ``sky`` (``(N, h, w)`` bool, True = sky), and non-finite depth or confidence. The threshold:
    ``percentile`` (0-100) of the positive confidences (see ``confidence_threshold``), or with
    ``percentile=None`` the adaptive threshold (``adaptive_confidence_threshold``, needs ``K`` ``(N, 3, 3)`` and
    ``T_world_cam`` ``(N, 4, 4)``), chosen on the pixels that pass every other test. ``drop_speckles``: also drop
    isolated depth values (``speckles``). ``report``, when given, is
    filled with what was cut: the threshold, the share of pixels it removed, the adaptive filter's evidence.
    """
    depth = np.asarray(depth)
    confidence = np.asarray(confidence)
    _check_stack("depth", depth)
    if confidence.shape != depth.shape:
        raise InvalidInputError(
            f"confidence shape {confidence.shape} does not match depth shape {depth.shape}")
    if d_max is not None and not (np.isfinite(d_max) and d_max > 0):
        raise InvalidInputError(f"d_max must be a positive finite distance in metres, got {d_max}")
    with np.errstate(invalid="ignore"):
        base = (depth > 0) & np.isfinite(depth) & np.isfinite(confidence) & (confidence > 0)
        if d_max is not None:
            base &= depth <= d_max
    if sky is not None:
        sky = np.asarray(sky)
        if sky.shape != depth.shape:
            raise InvalidInputError(f"sky mask shape {sky.shape} does not match depth shape {depth.shape}")
        base &= ~sky.astype(bool, copy=False)
    n_speckles = 0
    if drop_speckles:
        sp = speckles(depth, base)
        n_speckles = int(sp.sum())
        base &= ~sp
    info: dict
    if percentile is None:
        if K is None or T_world_cam is None:
            raise InvalidInputError("the adaptive confidence filter (percentile=None) needs K and T_world_cam")
        transfers = neighbour_transfers(depth, base, np.asarray(K, np.float64), validate_pose(T_world_cam),
                                        stride=sample_stride(*depth.shape[1:]))
        thr, info = adaptive_confidence_threshold(np.where(base, confidence, 0.0), transfers)
    else:
        thr = confidence_threshold(confidence, percentile)
        info = {"mode": "percentile", "percentile": float(percentile)}
    with np.errstate(invalid="ignore"):
        valid = base & (confidence > thr)
    if report is not None:
        n_base = int(base.sum())
        report.update(info, threshold=float(thr), kept=int(valid.sum()), speckles=n_speckles,
                      cut_share=float(1.0 - valid.sum() / n_base) if n_base else 0.0)
    return valid


def backproject_valid(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """World points of the kept pixels.

    depth ``(N, h, w)`` metres, valid ``(N, h, w)`` bool, K ``(N, 3, 3)``, T_world_cam ``(N, 4, 4)``
    -> (points ``(P, 3)`` float32 world frame, flat index ``(P,)`` int64 into ``(N, h, w)``, frame-major).
    """
    depth = np.asarray(depth)
    valid = np.asarray(valid, dtype=bool)
    _check_stack("depth", depth)
    n, h, w = depth.shape
    if valid.shape != depth.shape:
        raise InvalidInputError(f"valid shape {valid.shape} does not match depth shape {depth.shape}")
    K = np.asarray(K, np.float64)
    if K.shape != (n, 3, 3):
        raise InvalidInputError(f"K must have shape {(n, 3, 3)}, got {K.shape}")
    T = validate_pose(T_world_cam)
    if T.shape != (n, 4, 4):
        raise InvalidInputError(f"T_world_cam must have shape {(n, 4, 4)}, got {T.shape}")
    flat = np.flatnonzero(valid)
    z = depth.reshape(-1)[flat].astype(np.float32, copy=False)
    u_grid, v_grid = _flat_pixel_grid(h, w)
    M = np.zeros((n, 3, 4))  # [R K^-1 | t]: homogeneous pixel times depth -> world
    M[:, :, :3] = T[:, :3, :3] @ np.linalg.inv(K)
    M[:, :, 3] = T[:, :3, 3]
    M = M.astype(np.float32)
    out = np.empty((len(flat), 3), np.float32)
    bounds = np.searchsorted(flat, np.arange(n + 1) * (h * w))
    for f in range(n):  # a handful of frames; vectorized over pixels
        lo, hi = bounds[f], bounds[f + 1]
        local = flat[lo:hi] - f * h * w
        u, v, zf = u_grid[local], v_grid[local], z[lo:hi]
        for k in range(3):  # each world coordinate in a contiguous buffer, then one strided write
            c = u * M[f, k, 0]
            c += v * M[f, k, 1]
            c += M[f, k, 2]
            c *= zf
            c += M[f, k, 3]
            out[lo:hi, k] = c
    return out, flat


@lru_cache(maxsize=8)
def _flat_pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Flattened pixel-centre coordinates (u, v), each ``(h * w,)`` float32, read-only (cached)."""
    u, v = (g.reshape(-1) for g in pixel_grid(h, w))
    u.flags.writeable = False
    v.flags.writeable = False
    return u, v
