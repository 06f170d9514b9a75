"""Edge-preserving removal of per-pixel depth noise, gated on the noise the depth itself shows (issue 12).

A depth source may deliver i.i.d. per-pixel noise of ~1 % (3 cm at 3 m: the benchmark's whole 3 cm threshold) and
scattered gross errors its confidence does not flag. Fusion averages at most one pixel per frame of a 6-frame
submap, so most of that noise reaches the map. Here each frame's high-frequency noise is measured from the data
and only where it is clearly above what smooth depth shows is the depth replaced by local plane fits:

- Inverse depth ``q = 1 / d`` is an affine function of the pixel on a plane, so in every ``(2r+1)^2`` window the
  valid pixels are fitted with ``q = a + b (u - u_c) + c (v - v_c)`` (weighted least squares from box sums of the
  moments: vectorized, no loop per pixel). The window's residual standard deviation relative to ``a`` is its
  *roughness*; the frame's *noise* is the median roughness of its fully valid windows (depth edges and
  curvature are a minority of the windows, the median ignores them).
- A frame is smoothed only when its noise is at least ``min_noise`` (relative). Exact or smooth depth, the depth
  of a GFM without pixel noise, sensor depth at its quantization level stay untouched.
- Each pixel takes the fit of its own centred window when that window is as smooth as the frame's noise
  (``ROUGH_FACTOR`` times it); otherwise (the window crosses a depth edge) the smoothest of the 8 windows shifted
  by ``r`` towards one side, evaluated at the pixel, so no fit crosses a discontinuity; when no window is smooth,
  the pixel keeps its depth.
- Robust pass: pixels farther than ``OUTLIER_SIGMAS`` times the frame's noise from the fit of pass 1 are gross
  errors (or flying pixels between two surfaces): they get no weight in pass 2 and are dropped.

The pipeline runs it after frame opt and depth correction, on the depth the map gets (``engine.pipeline``): the
estimation stages keep the depth they were calibrated on. Depth is z-depth in metres ``(N, h, w)``; a relative
deviation of inverse depth equals that of depth to first order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from scarf_service.errors import InvalidInputError

ROUGH_FACTOR = 2.0
"""A window is smooth when its relative residual std is at most this multiple of the frame's noise."""
OUTLIER_SIGMAS = 4.0
"""A pixel farther than this many noise standard deviations from its fit is a gross error (dropped)."""
MIN_SUPPORT_SHARE = 0.5
"""A window needs at least this share of its pixels valid to be fitted."""
SHIFTS: tuple[tuple[int, int], ...] = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
"""Directions (dv, du) of the shifted windows, in units of the radius."""


@dataclass
class DenoiseResult:
    """depth ``(N, h, w)`` float32 metres (smoothed where applied, the input elsewhere), valid ``(N, h, w)`` bool (the
    input's valid minus the dropped gross errors), and per frame: ``noise`` (relative, median window roughness; NaN
    without a fully valid window), ``applied``, and the shares of the frame's valid pixels ``smoothed`` (took a
    fit), ``dropped`` (gross errors), ``kept_raw`` (no smooth window)."""

    depth: np.ndarray
    valid: np.ndarray
    noise: np.ndarray
    applied: np.ndarray
    smoothed: np.ndarray
    dropped: np.ndarray
    kept_raw: np.ndarray
    radius: int
    min_noise: float
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-ready record of what was measured and done, per frame."""
        return {"radius": self.radius, "min_noise": self.min_noise,
                "noise": [None if not np.isfinite(x) else round(float(x), 5) for x in self.noise],
                "applied": [bool(a) for a in self.applied],
                "smoothed": [round(float(x), 4) for x in self.smoothed],
                "dropped": [round(float(x), 4) for x in self.dropped],
                "kept_raw": [round(float(x), 4) for x in self.kept_raw]}


@dataclass
class _Fits:
    """Window fits of one frame, each ``(h, w)`` float32 at the window centre: value ``a``, slopes ``bu``, ``bv``
    (per pixel), relative roughness ``rough`` (inf where the window has too little support)."""

    a: np.ndarray
    bu: np.ndarray
    bv: np.ndarray
    rough: np.ndarray
    full: np.ndarray
    S0: np.ndarray
    rss: np.ndarray
    inv: tuple[np.ndarray, ...]
    """(i00, i01, i02, i11, i12, i22): the inverse normal matrix, for the leverage of a pixel in the window."""


def _sep(x: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
    """Correlation of ``x`` ``(h, w)`` with the separable kernel ``ky[:, None] * kx[None, :]`` centred on every
    pixel (zeros outside the image), float32."""
    return cv2.sepFilter2D(x, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_CONSTANT)


def _moments(q: np.ndarray, w: np.ndarray, radius: int) -> tuple[np.ndarray, ...]:
    """Window sums ``(h, w)`` float32 of weights ``w`` and weighted inverse depth ``q``: (S0, cu, cv, cuu, cvv, cuv,
    Sq, ru, rv, Sqq), the moments of the pixel offsets from the centre being separable correlations (kernels 1,
    offset, offset^2 per axis), so they come centred, without the cancellation of re-centred raw sums."""
    k = 2 * radius + 1
    one = np.ones(k, np.float32)
    off = np.arange(-radius, radius + 1, dtype=np.float32)
    off2 = off * off
    wq = w * q
    return (_sep(w, one, one), _sep(w, off, one), _sep(w, one, off), _sep(w, off2, one), _sep(w, one, off2),
            _sep(w, off, off), _sep(wq, one, one), _sep(wq, off, one), _sep(wq, one, off), _sep(wq * q, one, one))


def _solve(mom: tuple[np.ndarray, ...], radius: int) -> tuple[np.ndarray, ...]:
    """The weighted plane fits of the windows whose moments are ``mom`` (``_moments``, any shape): -> (a, bu, bv,
    rss, rough, ok, i00, i01, i02, i11, i12, i22), the 3x3 normal equations solved in closed form (cofactors)."""
    S0, cu, cv, cuu, cvv, cuv, Sq, ru, rv, Sqq = mom
    k = 2 * radius + 1
    # [[S0, cu, cv], [cu, cuu, cuv], [cv, cuv, cvv]] theta = [Sq, ru, rv]
    m00 = cuu * cvv - cuv * cuv
    m01 = cv * cuv - cu * cvv
    m02 = cu * cuv - cv * cuu
    m11 = S0 * cvv - cv * cv
    m12 = cu * cv - S0 * cuv
    m22 = S0 * cuu - cu * cu
    det = S0 * m00 + cu * m01 + cv * m02
    ok = (max(6.0, MIN_SUPPORT_SHARE * k * k) <= S0) & (det > 1e-4 * S0 * S0 * S0)
    with np.errstate(divide="ignore", invalid="ignore"):
        idet = np.where(ok, np.float32(1.0) / det, np.float32(0.0))
        a = (m00 * Sq + m01 * ru + m02 * rv) * idet
        bu = (m01 * Sq + m11 * ru + m12 * rv) * idet
        bv = (m02 * Sq + m12 * ru + m22 * rv) * idet
        rss = Sqq - a * Sq - bu * ru - bv * rv
        np.maximum(rss, 0.0, out=rss)
        rough = np.sqrt(rss / np.maximum(S0 - np.float32(3.0), np.float32(1.0))) / a
    ok &= (a > 0) & np.isfinite(rough)
    rough = np.where(ok, rough, np.inf)
    return a, bu, bv, rss, rough, ok, m00 * idet, m01 * idet, m02 * idet, m11 * idet, m12 * idet, m22 * idet


def _fit_windows(q: np.ndarray, w: np.ndarray, radius: int) -> _Fits:
    """Weighted plane fits ``q ~ a + bu (u - u_c) + bv (v - v_c)`` of inverse depth ``q`` ``(h, w)`` float32 with
    weights ``w`` ``(h, w)`` (0/1) in the window of radius ``radius`` around every centre ``(u_c, v_c)``."""
    k = 2 * radius + 1
    mom = _moments(q, w, radius)
    a, bu, bv, rss, rough, ok, *inv = _solve(mom, radius)
    return _Fits(a=a, bu=bu, bv=bv, rough=rough, full=ok & (k * k - 0.5 <= mom[0]), S0=mom[0], rss=rss,
                 inv=tuple(inv))


def _refit(f: _Fits, q: np.ndarray, w: np.ndarray, removed: np.ndarray, radius: int) -> _Fits:
    """``f`` (the fits with the weights of before) updated in place for the weights ``w`` ``(h, w)``, which differ
    only at the pixels ``removed`` ``(h, w)`` bool: only the windows that hold one of them are solved again."""
    k = 2 * radius + 1
    touched = np.flatnonzero(cv2.dilate(removed.astype(np.uint8), np.ones((k, k), np.uint8)))
    if len(touched) == 0:
        return f
    mom = tuple(x.reshape(-1)[touched] for x in _moments(q, w, radius))
    a, bu, bv, rss, rough, ok, *inv = _solve(mom, radius)
    for dst, src in zip((f.a, f.bu, f.bv, f.rss, f.rough, f.S0, *f.inv), (a, bu, bv, rss, rough, mom[0], *inv),
                        strict=True):
        dst.reshape(-1)[touched] = src
    f.full.reshape(-1)[touched] = ok & (k * k - 0.5 <= mom[0])
    return f


def _loo(f: _Fits, q: np.ndarray, p: np.ndarray, c: np.ndarray, du: np.ndarray | int, dv: np.ndarray | int
         ) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-out prediction of the pixels ``p`` (flat indices, each weighted 1 in the fit) from the windows
    centred at ``c`` (flat indices; the pixel is ``(du, dv)`` from the centre, inside the window): -> (prediction
    of q without the pixel, relative roughness of the window without it), each ``(len(p),)``; inf roughness where
    the window has no fit."""
    i00, i01, i02, i11, i12, i22 = (x.reshape(-1)[c] for x in f.inv)
    h = i00 + 2 * (i01 * du + i02 * dv) + i11 * du * du + 2 * i12 * du * dv + i22 * dv * dv
    fit = f.a.reshape(-1)[c] + f.bu.reshape(-1)[c] * du + f.bv.reshape(-1)[c] * dv
    r = q.reshape(-1)[p] - fit
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(h < 1.0 - 1e-6, 1.0 / (1.0 - h), np.inf)
        pred = q.reshape(-1)[p] - r * g
        rss = np.maximum(f.rss.reshape(-1)[c] - r * r * g, 0.0)
        rough = np.sqrt(rss / np.maximum(f.S0.reshape(-1)[c] - 4.0, 1.0)) / pred
    ok = np.isfinite(f.rough.reshape(-1)[c]) & np.isfinite(rough) & (pred > 0)
    return pred, np.where(ok, rough, np.inf)


def _gross_errors(f: _Fits, q: np.ndarray, m: np.ndarray, radius: int, limit: float, tol: float) -> np.ndarray:
    """Pixels ``(h, w)`` bool of ``m`` whose leave-one-out prediction from the smoothest of their centred and 8
    shifted windows (smooth: roughness without the pixel at most ``limit``) is off by more than ``tol``
    (relative): gross errors. A pixel without a smooth window is not judged."""
    h, w = q.shape
    with np.errstate(divide="ignore", invalid="ignore"):  # the centred window, on whole arrays (no gather)
        r = q - f.a
        g = np.where(f.inv[0] < 1.0 - 1e-6, 1.0 / (1.0 - f.inv[0]), np.inf)
        pred0 = q - r * g
        rough0 = np.sqrt(np.maximum(f.rss - r * r * g, 0.0) / np.maximum(f.S0 - 4.0, 1.0)) / pred0
        smooth0 = (rough0 <= limit) & np.isfinite(f.rough) & (pred0 > 0)
        out = m & smooth0 & (np.abs(q / pred0 - 1.0) > tol)
    p = np.flatnonzero(m & ~smooth0)  # the shifted windows only for the pixels whose centred one is not smooth
    if len(p) == 0:
        return out
    pv, pu = np.divmod(p, w)
    best = np.full(len(p), np.inf, np.float32)
    best_pred = np.full(len(p), np.nan, np.float32)
    for dv, du in SHIFTS:  # the pixel lies (-du r, -dv r) from the shifted centre
        cv_, cu_ = pv + dv * radius, pu + du * radius
        inside = (cv_ >= 0) & (cv_ < h) & (cu_ >= 0) & (cu_ < w)
        sel = np.flatnonzero(inside & ~(best <= limit))  # only where no smooth window was found yet
        if len(sel) == 0:
            continue
        pred, rough = _loo(f, q, p[sel], cv_[sel] * w + cu_[sel], -du * radius, -dv * radius)
        take = rough < best[sel]
        best[sel] = np.where(take, rough, best[sel])
        best_pred[sel] = np.where(take, pred, best_pred[sel])
    with np.errstate(divide="ignore", invalid="ignore"):
        out.reshape(-1)[p] = (best <= limit) & (np.abs(q.reshape(-1)[p] / best_pred - 1.0) > tol)
    return out


def _choose(f: _Fits, m: np.ndarray, radius: int, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel of ``m`` ``(h, w)`` the fitted inverse depth ``(h, w)`` of its centred window when that is smooth
    (roughness at most ``limit``), else of the smoothest shifted window that is; -> (value, has_fit) with NaN /
    False where none is (and off ``m``)."""
    h, w = f.a.shape
    val = np.where(f.rough <= limit, f.a, np.nan)
    todo = np.flatnonzero(m & ~(f.rough <= limit))
    if len(todo) == 0:
        return val, np.ones((h, w), bool)
    pv, pu = np.divmod(todo, w)
    best = np.full(len(todo), np.inf)
    best_val = np.full(len(todo), np.nan)
    for dv, du in SHIFTS:  # 8 candidate windows, vectorized over the pixels that need one
        cv_, cu_ = pv + dv * radius, pu + du * radius
        inside = (cv_ >= 0) & (cv_ < h) & (cu_ >= 0) & (cu_ < w)
        c = np.where(inside, cv_ * w + cu_, 0)
        r = np.where(inside, f.rough.reshape(-1)[c], np.inf)
        # the window centred at c evaluated at the pixel, which lies (-du r, -dv r) from it
        x = f.a.reshape(-1)[c] - du * radius * f.bu.reshape(-1)[c] - dv * radius * f.bv.reshape(-1)[c]
        take = (r < best) & (r <= limit) & (x > 0)
        best = np.where(take, r, best)
        best_val = np.where(take, x, best_val)
    flat = val.reshape(-1)
    flat[todo] = best_val
    return val, np.isfinite(val)


NOISE_SAMPLES = 12000
"""``pixel_noise`` samples the triples centred on a grid of about this many pixels per frame (every 2nd row and
column at 252 px, every 4th at 504 px; a standard error of the median of ~1 %)."""


def pixel_noise(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-frame relative per-pixel noise ``(N,)`` of depth ``(N, h, w)`` (m) where ``valid`` ``(N, h, w)``: from the
    second differences of inverse depth along rows and columns (zero on a plane), ``1.4826 median(|d2 / q|) /
    sqrt(6)`` over the valid triples centred on a grid of ``NOISE_SAMPLES`` pixels (robust to depth edges and gross
    errors, a minority of the triples); NaN for a frame without one. For i.i.d. noise of relative std sigma it
    returns sigma."""
    d = np.asarray(depth, np.float32)
    m = np.asarray(valid, bool) & (d > 0) & np.isfinite(d)
    s = max(2, round(float(np.sqrt(d.shape[1] * d.shape[2] / NOISE_SAMPLES))))
    with np.errstate(divide="ignore"):
        q = np.where(m, np.float32(1.0) / np.where(m, d, np.float32(1.0)), np.float32(0.0))
    n = d.shape[0]
    out = np.full(n, np.nan)
    rels, oks = [], []
    for lo, mid, hi in (((slice(1, -1, s), slice(0, -2, s)), (slice(1, -1, s), slice(1, -1, s)),
                         (slice(1, -1, s), slice(2, None, s))),
                        ((slice(0, -2, s), slice(1, -1, s)), (slice(1, -1, s), slice(1, -1, s)),
                         (slice(2, None, s), slice(1, -1, s)))):  # along rows, then along columns
        ok = m[(slice(None), *lo)] & m[(slice(None), *mid)] & m[(slice(None), *hi)]
        qm = q[(slice(None), *mid)]
        rels.append(np.abs((q[(slice(None), *lo)] + q[(slice(None), *hi)]) / np.where(ok, qm, np.float32(1.0))
                           - np.float32(2.0)).reshape(n, -1))
        oks.append(ok.reshape(n, -1))
    rel, ok = np.concatenate(rels, axis=1), np.concatenate(oks, axis=1)
    for i in range(n):  # one median per frame
        r = rel[i][ok[i]]
        if r.size:
            out[i] = 1.4826 * float(np.median(r)) / np.sqrt(6.0)
    return out


def denoise_depth(depth: np.ndarray, valid: np.ndarray, *, radius: int = 2, min_noise: float = 0.003
                  ) -> DenoiseResult:
    """Measure each frame's per-pixel noise and, where it is at least ``min_noise`` (relative), replace the depth by
    edge-preserving local plane fits in inverse depth and drop gross errors (see the module docstring).

    depth ``(N, h, w)`` z-depth (m), valid ``(N, h, w)`` bool (depth > 0 and finite where True). Frames below the
    gate come back unchanged (bit for bit).
    """
    depth = np.asarray(depth, np.float32)
    valid = np.asarray(valid, bool)
    if depth.ndim != 3 or valid.shape != depth.shape:
        raise InvalidInputError(f"depth (N, h, w) and valid of the same shape needed, got {depth.shape}, "
                                f"{valid.shape}")
    if radius < 1:
        raise InvalidInputError(f"radius must be >= 1, got {radius}")
    n = depth.shape[0]
    out_d = depth.copy()
    out_v = valid.copy()
    noise = pixel_noise(depth, valid)
    applied = np.zeros(n, bool)
    smoothed, dropped, kept_raw = np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(n):  # a handful of frames; vectorized over pixels
        m = valid[i] & (depth[i] > 0) & np.isfinite(depth[i])
        n_valid = int(m.sum())
        if n_valid == 0:
            continue
        sigma = float(noise[i])
        if not sigma >= min_noise:
            continue
        applied[i] = True
        q = np.where(m, 1.0 / np.where(m, depth[i], 1.0), 0.0).astype(np.float32)
        w = m.astype(np.float32)
        f1 = _fit_windows(q, w, radius)
        limit = ROUGH_FACTOR * sigma
        outlier = _gross_errors(f1, q, m, radius, limit, OUTLIER_SIGMAS * sigma)
        w2 = np.where(outlier, np.float32(0.0), w)
        f2 = _refit(f1, q, w2, outlier, radius)
        keep = m & ~outlier
        val2, has2 = _choose(f2, keep, radius, limit)
        fit = keep & has2
        with np.errstate(divide="ignore"):
            out_d[i] = np.where(fit, 1.0 / np.where(fit, val2, 1.0), depth[i])
        out_v[i] = keep
        smoothed[i] = fit.sum() / n_valid
        dropped[i] = outlier.sum() / n_valid
        kept_raw[i] = (keep & ~has2).sum() / n_valid
    return DenoiseResult(depth=out_d, valid=out_v, noise=noise, applied=applied, smoothed=smoothed, dropped=dropped,
                         kept_raw=kept_raw, radius=radius, min_noise=min_noise)
