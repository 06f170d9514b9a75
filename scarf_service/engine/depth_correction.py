"""Per-frame depth correction richer than one scale (issue 12): a low-order field per frame, fitted jointly over a
submap's frames from dense depth transfers with the known poses, gated on held-out pairs and pixels.

A GFM's depth error is not only a per-frame scale: a smooth tilt across the image, an affine shift, a
low-frequency warp leave errors that one scale per frame cannot remove. After frame-scale optimization
(depth ``d`` already multiplied by the frame scales, metres), frame i's depth becomes

    d'_i(u) = d_i(u) * exp(c_i + sum_k theta_ik * B_k(u)) + e_i * m_i

with ``B_k`` a low-order basis of the centred image coordinates ``x = (u - (w-1)/2) / (w/2)``,
``y = (v - (h-1)/2) / (h/2)`` (about [-1, 1]): ``tilt`` = (x, y), ``quadratic`` = (x, y, x^2 - 1/3, y^2 - 1/3,
x*y); ``c_i`` a log-scale refinement (folded into the frame scale by the caller), ``e_i`` an optional shift as a
fraction of the frame's median depth ``m_i`` (``*_shift`` modes).

Observations: every ordered frame pair (i, j) of the submap, frame i's valid depth (sampled on a grid)
transferred into frame j with the poses ``T_world_cam`` (as ``engine.consistency.transfer_depth``); the residual
is ``r = log z_ij - log d'_j(u_j)`` (unitless). Its Jacobian in frame i's parameters is
``g * d log d'_i / d theta`` with ``g = (z_ij - t_z) / z_ij`` (how much of z_ij scales with frame i's depth), in
frame j's ``-d log d'_j / d theta``. Gauss-Newton with the transfers redone at every iteration (the landing pixel
moves with the correction), Huber weights on the robust residual scale, occlusions (``|r|`` beyond
``consistency.OCCLUSION_LOG`` or 5 robust sigmas) rejected, each pair counted as at most ``PAIR_EFFECTIVE``
independent samples (the errors are spatially correlated), Gaussian priors toward no correction, and the gauge:
the mean over the frames of ``c`` and of every coefficient is held at 0 (the absolute scale stays the one of the
metric frame scales; a field common to all frames is only weakly observable from transfers and is not
corrected: without this gauge the fit ran off to common tilts of 10-15 %).

Gates (it must not hurt where the depth has no such error, nor where the error has another form), in order:
(1) per frame, cross-validation on held-out pairs (``pair_folds``): the correction fitted on one fold must lower
the median ``|r|`` of the other fold's pairs touching the frame by ``min_gain`` against the same correction with
that frame's part removed; (2) no coefficient beyond ``MAX_COEFF``; (3) adequacy: refitted on all pairs with the
rejected frames held at no correction, the correction must remove at least half of the held-out pixels' median
``|r|`` (one sample in ``HOLDOUT_MOD``, interleaved on the grid, is never fitted): ``MAX_ADEQUATE_RATIO``;
(4) a field common to all frames (``SHARED_MODE``, with per-frame scales) must not explain the residual about as
well (``SHARED_MARGIN``). A frame or submap that fails keeps its depth as it was and the result says why.

Cost (6 frames; about 330 transfers of ~3000 samples when accepted): 0.4-0.5 s of one core at 252x189, 0.6-0.7 s
at 504x378 measured on a loaded box; 0.12-0.26 s when gate (1) already rejects. numpy only, no loop per pixel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np

from scarf_service.engine.consistency import MIN_Z, OCCLUSION_LOG, sample_stride
from scarf_service.errors import InvalidInputError

Mode = Literal["off", "tilt", "tilt_shift", "quadratic", "quadratic_shift"]
MODES: tuple[str, ...] = ("off", "tilt", "tilt_shift", "quadratic", "quadratic_shift")

SAMPLES_PER_TRANSFER = 3000
"""About this many pixels of a frame are transferred per pair (``consistency.sample_stride``)."""
ITERATIONS = 3
"""Gauss-Newton iterations per fit (each with the transfers redone)."""
PAIR_EFFECTIVE = 300.0
"""A pair's residuals count as at most this many independent samples (its errors are spatially correlated)."""
MIN_PAIR_SAMPLES = 100
"""A pair with fewer fit samples than this is not used."""
MIN_SIGMA = 0.002
"""Floor of the robust residual scale (log units)."""
HUBER_K = 1.5
"""Huber threshold in robust sigmas."""
REJECT_SIGMAS = 5.0
"""Residuals beyond this many robust sigmas (or OCCLUSION_LOG) are occlusions or gross errors: not used."""
PRIOR_SIGMA = {"c": 0.05, "lin": 0.03, "quad": 0.02, "shift": 0.03}
"""Priors toward no correction: log-scale refinement, linear and quadratic coefficients (log units at the image
border), shift (fraction of the median depth)."""
GAUGE_WEIGHT = 1e6
"""Weight (relative to the data) of the constraint mean(c) = 0."""
DEFAULT_MIN_GAIN = 0.05
"""A correction is kept only when it lowers the held-out median |r| by at least this fraction."""
MAX_ADEQUATE_RATIO = 0.5
"""The correction is kept only when it removes at least half of the held-out median |r| of the submap (ratio
after / before at most this): a field of the model's form explains nearly all of the inconsistency it causes
(measured on the held-out tilt model: ratio 0.23-0.37, down to the noise); one that explains only part of it is
fitting part of an error of another form (a warp, an affine shift: ratio 0.57-0.91), and there the fitted part
is not a faithful estimate of the frame's error (measured: precision 64.6 -> 62.9 %, room, affine_warp)."""
MAX_COEFF = 0.10
"""A frame whose fitted log-scale refinement or coefficient exceeds this (log units; 10 % at the image border)
is rejected: no GFM tilt is that large after frame opt, a fit that goes there has run off along a weak mode."""
SHARED_MODE = "quadratic"
"""Basis of the alternative model of the gate: one field common to all frames of the submap."""
SHARED_MARGIN = 0.15
"""The per-frame correction is rejected when the shared field's held-out median |r| is within this fraction of
its own: transfers cannot tell a bias common to all frames (a lens-like radial warp) from per-frame tilts that
it mimics between overlapping views (measured with a common radial warp of 4 %: per-frame tilts of 3.4-3.8 %
accepted, precision 52.2 -> 42.2 % on the flat kind), and a common field is not observable well enough from
transfers to correct it."""
HOLDOUT_MOD = 4
"""One sample in HOLDOUT_MOD (interleaved on the grid) is held out of the fit."""


def basis_names(mode: str) -> list[str]:
    """Names of the field's basis functions for ``mode`` (without the constant and the shift)."""
    if mode.startswith("tilt"):
        return ["x", "y"]
    if mode.startswith("quadratic"):
        return ["x", "y", "xx", "yy", "xy"]
    raise InvalidInputError(f"unknown depth correction mode {mode!r}; expected one of {MODES[1:]}")


def basis(uv: np.ndarray, h: int, w: int, mode: str) -> np.ndarray:
    """Basis functions at pixels ``uv`` ``(M, 2)`` (x right, y down, pixels of an ``(h, w)`` image) -> ``(M, K)``
    float64, centred image coordinates (about [-1, 1]); quadratic terms minus their mean over the image."""
    x = (uv[:, 0] - (w - 1) / 2.0) / (w / 2.0)
    y = (uv[:, 1] - (h - 1) / 2.0) / (h / 2.0)
    cols = [x, y]
    if mode.startswith("quadratic"):
        cols += [x * x - 1.0 / 3.0, y * y - 1.0 / 3.0, x * y]
    return np.stack(cols, axis=1)


@lru_cache(maxsize=8)
def _basis_grid(h: int, w: int, mode: str) -> np.ndarray:
    """The basis at every pixel of an ``(h, w)`` image, ``(K, h * w)`` float64 (read-only, cached)."""
    v, u = np.mgrid[0:h, 0:w]
    B = basis(np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64), h, w, mode).T.copy()
    B.flags.writeable = False
    return B


@dataclass
class DepthCorrection:
    """A fitted correction of N frames.

    mode: the basis (``MODES``); log_scale ``(N,)`` c_i (already in the frame scales once applied by the caller);
    coeffs ``(N, K)`` field coefficients (``basis_names``); shift ``(N,)`` e_i (fraction of ``median_depth``);
    median_depth ``(N,)`` metres; accepted ``(N,)`` bool (a rejected frame has all of its parameters 0).
    residual_before / residual_after: held-out median |r| of all pairs without / with the correction;
    per_frame_gain ``(N,)``: relative rise of the held-out median |r| of a frame's pairs when its correction is
    removed; reason: "ok", or why nothing was corrected; seconds: wall time of the stage.
    """

    mode: str
    log_scale: np.ndarray
    coeffs: np.ndarray
    shift: np.ndarray
    median_depth: np.ndarray
    accepted: np.ndarray
    reason: str
    residual_before: float = float("nan")
    residual_after: float = float("nan")
    per_frame_gain: np.ndarray | None = None
    seconds: float = 0.0
    diagnostics: dict = field(default_factory=dict)

    @property
    def applied(self) -> bool:
        """Whether any frame is corrected."""
        return bool(np.any(self.accepted))

    def field(self, h: int, w: int) -> np.ndarray:
        """The multiplicative field without the constant, ``exp(sum_k theta_k B_k)`` ``(N, h, w)`` float64 (1 for a
        frame without correction)."""
        out = np.ones((len(self.coeffs), h, w))
        on = np.flatnonzero(np.any(self.coeffs != 0, axis=1))
        if len(on):
            out[on] = np.exp(self.coeffs[on] @ _basis_grid(h, w, self.mode)).reshape(-1, h, w)
        return out

    def apply(self, depth: np.ndarray, *, with_scale: bool = True) -> np.ndarray:
        """Corrected depth ``(N, h, w)`` float32 of depth ``(N, h, w)`` metres (0 = invalid stays 0).
        ``with_scale`` False leaves out exp(c) (the caller has put it into the frame scales)."""
        _, h, w = depth.shape
        mult = self.field(h, w)
        if with_scale:
            mult = mult * np.exp(self.log_scale)[:, None, None]
        out = depth * mult + (self.shift * self.median_depth)[:, None, None]
        return np.where((depth > 0) & (out > 0), out, 0.0).astype(np.float32)

    def undo(self, depth: np.ndarray) -> np.ndarray:
        """The inverse of ``apply(..., with_scale=False)``: depth ``(N, h, w)`` metres as it was before the field
        (the caller divides by the frame scales after)."""
        _, h, w = depth.shape
        out = (depth - (self.shift * self.median_depth)[:, None, None]) / self.field(h, w)
        return np.where((depth > 0) & (out > 0), out, 0.0).astype(np.float32)

    def summary(self) -> dict:
        """JSON-able record: mode, per frame the coefficients, shift, log-scale refinement, accepted, gain."""
        return {"mode": self.mode, "reason": self.reason, "applied": self.applied,
                "basis": basis_names(self.mode), "coeffs": self.coeffs.tolist(), "log_scale": self.log_scale.tolist(),
                "shift": self.shift.tolist(), "median_depth": self.median_depth.tolist(),
                "accepted": self.accepted.tolist(),
                "per_frame_gain": None if self.per_frame_gain is None else self.per_frame_gain.tolist(),
                "residual_before": self.residual_before, "residual_after": self.residual_after,
                "seconds": self.seconds, **self.diagnostics}

    @staticmethod
    def from_summary(d: dict) -> DepthCorrection:
        """Back from ``summary()`` (e.g. to undo a stored submap's correction)."""
        return DepthCorrection(mode=d["mode"], log_scale=np.asarray(d["log_scale"], np.float64),
                               coeffs=np.asarray(d["coeffs"], np.float64).reshape(len(d["log_scale"]), -1),
                               shift=np.asarray(d["shift"], np.float64),
                               median_depth=np.asarray(d["median_depth"], np.float64),
                               accepted=np.asarray(d["accepted"], bool), reason=d.get("reason", "ok"))


def none_correction(n: int, mode: str, median_depth: np.ndarray | None = None, reason: str = "off") -> DepthCorrection:
    """The identity correction of ``n`` frames."""
    k = len(basis_names(mode))
    return DepthCorrection(mode=mode, log_scale=np.zeros(n), coeffs=np.zeros((n, k)), shift=np.zeros(n),
                           median_depth=np.ones(n) if median_depth is None else median_depth,
                           accepted=np.zeros(n, bool), reason=reason)


@dataclass
class _Pair:
    """Residuals of one ordered pair at the current parameters: r ``(M,)``, the basis of the sample in frame i
    ``Bi`` and at its landing pixel in j ``Bj`` ``(M, K)``, g ``(M,)``, d'_i / d'_j ``(M,)`` at both ends
    (metres), held ``(M,)`` bool."""

    i: int
    j: int
    r: np.ndarray
    Bi: np.ndarray
    Bj: np.ndarray
    g: np.ndarray
    di: np.ndarray
    dj: np.ndarray
    held: np.ndarray


def _params(n: int, k: int, shift: bool) -> int:
    return 1 + k + int(shift)


def _unpack(theta: np.ndarray, mode: str, n: int, k: int, use_shift: bool, med: np.ndarray,
            accepted: np.ndarray) -> DepthCorrection:
    sh = theta[:, 1 + k] if use_shift else np.zeros(n)
    return DepthCorrection(mode=mode, log_scale=theta[:, 0].copy(), coeffs=theta[:, 1:1 + k].copy(),
                           shift=np.asarray(sh, np.float64).copy(), median_depth=med, accepted=accepted.copy(),
                           reason="ok")


class _Transfers:
    """The sampled pixels of every frame (every ``stride``-th row and column of ``valid``), their rays, basis and
    held-out flags, computed once; ``residuals`` transfers a corrected depth with them (what
    ``consistency.transfer_depth`` does, without re-sampling the grid at every call). valid ``(N, h, w)``, K
    ``(N, 3, 3)``, T ``(N, 4, 4)`` camera-to-world."""

    def __init__(self, valid: np.ndarray, K: np.ndarray, T: np.ndarray, stride: int, mode: str) -> None:
        self.n, self.h, self.w = valid.shape
        self.valid = valid.reshape(self.n, -1)
        self.K, self.T, self.mode, self.stride = K, T, mode, stride
        grid = np.zeros((self.h, self.w), bool)
        grid[stride // 2::stride, stride // 2::stride] = True
        self.flat, self.uv, self.rays, self.B, self.held = [], [], [], [], []
        for i in range(self.n):
            f = np.flatnonzero(grid & valid[i])
            v, u = np.divmod(f, self.w)
            uv = np.stack([u, v], axis=1).astype(np.float64)
            Ki = K[i]
            self.flat.append(f)
            self.uv.append(uv)
            self.rays.append(np.stack([(u - Ki[0, 2]) / Ki[0, 0], (v - Ki[1, 2]) / Ki[1, 1], np.ones(len(f))]))
            self.B.append(basis(uv, self.h, self.w, "quadratic"))
            self.held.append(((u // stride) + 2 * (v // stride)) % HOLDOUT_MOD == 0)

    def residuals(self, depth_c: np.ndarray, pairs: list[tuple[int, int]]) -> list[_Pair]:
        """Residuals of ``depth_c`` ``(N, h, w)`` (corrected depth, metres) for every ordered pair."""
        D = depth_c.reshape(self.n, -1)
        out = []
        for i, j in pairs:
            z = D[i][self.flat[i]].astype(np.float64)
            Rj = self.T[j, :3, :3].T
            R_ji = Rj @ self.T[i, :3, :3]
            t_ji = Rj @ (self.T[i, :3, 3] - self.T[j, :3, 3])
            P = R_ji @ (self.rays[i] * z) + t_ji[:, None]
            zj = P[2]
            front = (zj > MIN_Z) & (z > 0)
            Kj = self.K[j]
            with np.errstate(divide="ignore", invalid="ignore"):
                uj = np.where(front, Kj[0, 0] * P[0] / zj + Kj[0, 2], -1.0)
                vj = np.where(front, Kj[1, 1] * P[1] / zj + Kj[1, 2], -1.0)
            ui, vi = np.rint(uj).astype(np.int64), np.rint(vj).astype(np.int64)
            inb = front & (ui >= 0) & (ui < self.w) & (vi >= 0) & (vi < self.h)
            tgt = np.where(inb, vi * self.w + ui, 0)
            ok = inb & self.valid[j][tgt] & (D[j][tgt] > 0)
            if not ok.any():
                continue
            dj = D[j][tgt[ok]].astype(np.float64)
            zo = zj[ok]
            uvj = np.stack([uj[ok], vj[ok]], axis=1)
            out.append(_Pair(i, j, np.log(zo / dj), self.B[i][ok], basis(uvj, self.h, self.w, "quadratic"),
                             (zo - t_ji[2]) / zo, z[ok], dj, self.held[i][ok]))
        return out


def _held_cost(res: list[_Pair], n: int) -> tuple[float, np.ndarray]:
    """Held-out median |r| of all pairs and per frame (pairs touching it), occlusions (|r| >= OCCLUSION_LOG)
    left out -> (all, (N,) per frame; nan where a frame has none)."""
    allr: list[np.ndarray] = []
    per: list[list[np.ndarray]] = [[] for _ in range(n)]
    for p in res:
        a = np.abs(p.r[p.held])
        a = a[a < OCCLUSION_LOG]
        allr.append(a)
        per[p.i].append(a)
        per[p.j].append(a)
    tot = float(np.median(np.concatenate(allr))) if allr and sum(map(len, allr)) else float("nan")
    pf = np.array([float(np.median(np.concatenate(x))) if x and sum(map(len, x)) else np.nan for x in per])
    return tot, pf


def _fit(depth: np.ndarray, tr: _Transfers, pairs: list[tuple[int, int]], med: np.ndarray, locked: np.ndarray,
         shared: bool = False) -> tuple[np.ndarray, dict]:
    """Gauss-Newton over all frames' parameters ``(N, P)`` of ``tr.mode``: per frame (default; ``locked`` frames
    stay at 0, the mean of every parameter over the free frames is held at 0: the submap's common scale and field
    stay those of the frame scales), or ``shared``: per frame only the log-scale (mean held at 0) and ONE field of
    ``tr.mode``'s basis common to all frames (the alternative model of the gate: a bias of the depth source the
    same in every frame; basis ``SHARED_MODE``). -> (theta ``(N, P)``, info)."""
    n = depth.shape[0]
    mode = SHARED_MODE if shared else tr.mode
    k = len(basis_names(mode))
    use_shift = mode.endswith("_shift")
    P = _params(n, k, use_shift)
    field_prior = [PRIOR_SIGMA["lin"]] * 2 + [PRIOR_SIGMA["quad"]] * (k - 2)
    free = ~locked
    # reduced parameters phi, theta = M phi; priors, gauge rows and locks in phi's space
    if shared:
        R = n + k
        M = np.zeros((n * P, R))
        M[np.arange(n) * P, np.arange(n)] = 1.0
        for q in range(k):
            M[np.arange(n) * P + 1 + q, n + q] = 1.0
        lam = np.array([PRIOR_SIGMA["c"]] * n + field_prior) ** -2.0
        lam[:n][locked] = 1e12
        gauges = [np.concatenate([free / max(int(free.sum()), 1), np.zeros(k)])]
    else:
        R = n * P
        M = np.eye(R)
        lam = np.tile(np.array([PRIOR_SIGMA["c"]] + field_prior + ([PRIOR_SIGMA["shift"]] if use_shift else []))
                      ** -2.0, n)
        lam = np.where(np.repeat(locked, P), 1e12, lam)
        gauges = []
        for q in range(P):
            gv = np.zeros(R)
            gv[q::P] = free / max(int(free.sum()), 1)
            gauges.append(gv)
    phi = np.zeros(R)
    theta = np.zeros((n, P))
    info: dict = {"iterations": 0, "sigma": None, "used": 0}
    for _ in range(ITERATIONS):
        corr = _unpack(theta, mode, n, k, use_shift, med, np.ones(n, bool))
        depth_c = corr.apply(depth)
        res = tr.residuals(depth_c, pairs)
        # robust scale and occlusion test around each pair's median (a frame far off in scale is not an outlier)
        centre = [float(np.median(p.r[~p.held])) if np.any(~p.held) else 0.0 for p in res]
        fit_r = [p.r[~p.held] - c for p, c in zip(res, centre, strict=True)]
        if not fit_r or sum(map(len, fit_r)) < MIN_PAIR_SAMPLES:
            break
        rr = np.abs(np.concatenate(fit_r))
        rr = rr[rr < OCCLUSION_LOG]
        if len(rr) < MIN_PAIR_SAMPLES:
            break
        sigma = max(MIN_SIGMA, 1.4826 * float(np.median(rr)))
        H = np.zeros((n * P, n * P))
        b = np.zeros(n * P)
        used = 0
        for p, c0 in zip(res, centre, strict=True):
            dev = np.abs(p.r - c0)
            m = (~p.held) & (dev < min(OCCLUSION_LOG, REJECT_SIGMAS * sigma))
            if m.sum() < MIN_PAIR_SAMPLES:
                continue
            r = p.r[m]
            # d log d' / d theta at both ends: (1, B, m/d') with the multiplicative part's share (d' - e m) / d'
            mi = np.concatenate([np.ones((len(r), 1)), p.Bi[m][:, :k]], axis=1)
            mj = np.concatenate([np.ones((len(r), 1)), p.Bj[m][:, :k]], axis=1)
            if use_shift:
                shi, shj = theta[p.i, -1] * med[p.i], theta[p.j, -1] * med[p.j]
                mi = np.concatenate([mi * ((p.di[m] - shi) / p.di[m])[:, None], (med[p.i] / p.di[m])[:, None]], 1)
                mj = np.concatenate([mj * ((p.dj[m] - shj) / p.dj[m])[:, None], (med[p.j] / p.dj[m])[:, None]], 1)
            Ji = p.g[m][:, None] * mi
            Jj = -mj
            a = dev[m] / sigma
            wgt = np.where(a <= HUBER_K, 1.0, HUBER_K / np.maximum(a, 1e-12))
            wgt *= min(1.0, PAIR_EFFECTIVE / len(r)) / sigma ** 2
            si, sj = slice(p.i * P, (p.i + 1) * P), slice(p.j * P, (p.j + 1) * P)
            Jiw, Jjw = Ji * wgt[:, None], Jj * wgt[:, None]
            H[si, si] += Jiw.T @ Ji
            H[sj, sj] += Jjw.T @ Jj
            H[si, sj] += Jiw.T @ Jj
            H[sj, si] += Jjw.T @ Ji
            b[si] += Jiw.T @ r
            b[sj] += Jjw.T @ r
            used += len(r)
        if used == 0:
            break
        Hr, br = M.T @ H @ M, M.T @ b
        # priors toward no correction (on phi + delta), the gauges, locked parameters at 0
        Hr[np.diag_indices_from(Hr)] += lam
        br += lam * phi
        scale = GAUGE_WEIGHT * float(np.mean(np.diag(Hr)))
        for gv in gauges:
            Hr += scale * np.outer(gv, gv)
            br += scale * gv * float(gv @ phi)
        try:
            delta = -np.linalg.solve(Hr, br)
        except np.linalg.LinAlgError:
            break
        phi = phi + delta
        theta = (M @ phi).reshape(n, P)
        if not shared:
            theta[locked] = 0.0
        info = {"iterations": info["iterations"] + 1, "sigma": sigma, "used": used}
        if np.max(np.abs(delta)) < 1e-4:
            break
    return theta, info


def pair_folds(pairs: list[tuple[int, int]], n: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Split ordered ``pairs`` into two folds for cross-validation (both directions of a pair in the same fold):
    unordered pairs, nearest first, each to the fold where its two frames have fewer pairs so far, so that every
    frame with at least two partners has one in each fold."""
    und = sorted({(min(i, j), max(i, j)) for i, j in pairs}, key=lambda p: (p[1] - p[0], p[0]))
    count = np.zeros((2, n), np.int64)
    fold: dict[tuple[int, int], int] = {}
    for a, b in und:
        f = int(count[1, a] + count[1, b] < count[0, a] + count[0, b])
        if count[0, a] + count[0, b] == count[1, a] + count[1, b]:
            f = (a + b) % 2
        fold[(a, b)] = f
        count[f, [a, b]] += 1
    A = [p for p in pairs if fold[(min(p), max(p))] == 0]
    B = [p for p in pairs if fold[(min(p), max(p))] == 1]
    return A, B


def _abs_residuals(res: list[_Pair], n: int, only_held: bool = False) -> list[list[np.ndarray]]:
    """Per frame, the |r| (occlusions left out) of the pairs touching it."""
    per: list[list[np.ndarray]] = [[] for _ in range(n)]
    for p in res:
        a = np.abs(p.r[p.held] if only_held else p.r)
        a = a[a < OCCLUSION_LOG]
        per[p.i].append(a)
        per[p.j].append(a)
    return per


def _median(xs: list[np.ndarray]) -> float:
    v = np.concatenate(xs) if xs else np.zeros(0)
    return float(np.median(v)) if len(v) else float("nan")


def fit_depth_correction(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                         mode: str = "tilt", *, pairs: list[tuple[int, int]] | None = None,
                         min_gain: float = DEFAULT_MIN_GAIN) -> DepthCorrection:
    """Fit and gate the per-frame correction of a submap's depth.

    depth ``(N, h, w)`` z-depth in metres (frame scales applied; 0 = invalid), valid ``(N, h, w)`` bool (the
    pixels fit to), K ``(N, 3, 3)``, T_world_cam ``(N, 4, 4)`` camera-to-world, ``mode`` one of ``MODES[1:]``,
    ``pairs`` ordered frame pairs (default: every ordered pair). -> DepthCorrection (identity, with its reason,
    where nothing passed the gate).

    Gate, per frame: the pairs are split in two folds (``pair_folds``); the correction fitted on one fold must
    lower the median |r| of the other fold's pairs touching the frame by ``min_gain`` against the same
    correction with that frame's part removed (both folds pooled). A smooth error that is not of the model's form
    (a warp) looks like a different tilt in every overlap region: fitted on some pairs, it does not carry over to
    the others. Then a refit on all pairs with the rejected frames held at no correction, kept only where the
    held-out pixels' median |r| of all pairs drops by ``min_gain``.
    """
    t0 = time.perf_counter()
    depth = np.asarray(depth, np.float32)
    valid = np.asarray(valid, bool) & (depth > 0)
    K = np.asarray(K, np.float64)
    T = np.asarray(T_world_cam, np.float64)
    if depth.ndim != 3 or valid.shape != depth.shape or K.shape != (len(depth), 3, 3) or T.shape != (len(depth), 4, 4):
        raise InvalidInputError(f"depth (N, h, w), valid, K (N, 3, 3), T (N, 4, 4) needed, got {depth.shape}, "
                                f"{valid.shape}, {K.shape}, {T.shape}")
    n, h, w = depth.shape
    k = len(basis_names(mode))
    use_shift = mode.endswith("_shift")
    med = np.array([float(np.median(d[v])) if v.any() else 1.0 for d, v in zip(depth, valid, strict=True)])
    ident = none_correction(n, mode, med, reason="ok")

    def done(c: DepthCorrection, reason: str) -> DepthCorrection:
        c.reason = reason
        c.seconds = time.perf_counter() - t0
        return c

    if n < 3 or valid.reshape(n, -1).sum(1).min() < MIN_PAIR_SAMPLES:
        return done(ident, "too few frames or too little valid depth")
    pairs = pairs if pairs is not None else [(i, j) for i in range(n) for j in range(n) if i != j]
    stride = sample_stride(h, w, SAMPLES_PER_TRANSFER)
    tr = _Transfers(valid, K, T, stride, mode)
    base = tr.residuals(depth, pairs)
    pairs = [(p.i, p.j) for p in base if len(p.r) >= MIN_PAIR_SAMPLES]
    cost0, pf0 = _held_cost(base, n)
    ident.residual_before = ident.residual_after = cost0
    if not np.isfinite(cost0) or not pairs:
        return done(ident, "no overlapping pairs")
    seen = np.zeros(n, bool)
    for i, j in pairs:
        seen[[i, j]] = True

    def corr_of(theta: np.ndarray) -> DepthCorrection:
        return _unpack(theta, mode, n, k, use_shift, med, seen)

    # cross-validation over pair folds, leave-one-frame-out
    fit_r: list[list[np.ndarray]] = [[] for _ in range(n)]
    loo_r: list[list[np.ndarray]] = [[] for _ in range(n)]
    iters = 0
    fold_theta = []
    for fit_pairs, eval_pairs in (pair_folds(pairs, n), pair_folds(pairs, n)[::-1]):
        if not fit_pairs or not eval_pairs:
            continue
        th, info = _fit(depth, tr, fit_pairs, med, ~seen)
        fold_theta.append(th)
        iters += info["iterations"]
        depth_fold = corr_of(th).apply(depth)
        per = _abs_residuals(tr.residuals(depth_fold, eval_pairs), n)
        for i in range(n):
            touching = [p for p in eval_pairs if i in p]
            if not touching or not np.any(th[i]):
                continue
            depth_loo = depth_fold.copy()  # frame i's correction removed, the others kept
            depth_loo[i] = depth[i]
            loo = _abs_residuals(tr.residuals(depth_loo, touching), n)
            fit_r[i] += per[i]
            loo_r[i] += loo[i]
    gain = np.array([(_median(loo_r[i]) / _median(fit_r[i]) - 1.0) if fit_r[i] and _median(fit_r[i]) > 0 else 0.0
                     for i in range(n)])
    gain = np.nan_to_num(gain, nan=0.0)
    keep = seen & (gain >= min_gain)
    if keep.any():
        # plausibility of the joint fit (all pairs) of the frames that passed
        theta, info = _fit(depth, tr, pairs, med, ~keep)
        iters += info["iterations"]
        plausible = np.max(np.abs(theta), axis=1) <= MAX_COEFF
        if not plausible[keep].all():
            keep &= plausible
            if keep.any():
                theta, info = _fit(depth, tr, pairs, med, ~keep)
                iters += info["iterations"]
    diag: dict = {"iterations": iters, "stride": stride, "pairs": len(pairs),
                  "fold_coeffs": [t[:, 1:].tolist() for t in fold_theta],
                  "frame_residual_before": [None if not np.isfinite(x) else float(x) for x in pf0]}
    ident.per_frame_gain = gain
    ident.diagnostics = diag
    if not keep.any():
        return done(ident, "no frame's correction carries over to held-out pairs")
    diag["iterations"] = iters
    diag["sigma"] = info["sigma"]
    final = _unpack(theta, mode, n, k, use_shift, med, keep)
    final.coeffs[~keep] = 0.0
    final.log_scale[~keep] = 0.0
    final.shift[~keep] = 0.0
    cost1, pf1 = _held_cost(tr.residuals(final.apply(depth), pairs), n)
    diag["frame_residual_after"] = [None if not np.isfinite(x) else float(x) for x in pf1]
    final.per_frame_gain = gain
    final.residual_before, final.residual_after = cost0, cost1
    final.diagnostics = diag
    if not (cost1 <= MAX_ADEQUATE_RATIO * cost0):
        ident.residual_after = cost0
        diag["rejected_residual_after"] = cost1
        return done(ident, f"held-out residual {cost0:.4f} -> {cost1:.4f}: the model explains too little of it")
    # the alternative: one field shared by all frames (and per-frame scales)
    th_sh, info = _fit(depth, tr, pairs, med, ~seen, shared=True)
    diag["iterations"] += info["iterations"]
    shared = _unpack(th_sh, SHARED_MODE, n, len(basis_names(SHARED_MODE)), False, med, seen)
    cost_sh, _ = _held_cost(tr.residuals(shared.apply(depth), pairs), n)
    diag["shared_residual"] = cost_sh
    diag["shared_coeffs"] = th_sh[0, 1:].tolist()
    if cost_sh <= (1.0 + SHARED_MARGIN) * cost1:
        ident.residual_after = cost0
        diag["rejected_residual_after"] = cost1
        return done(ident, f"held-out residual {cost0:.4f} -> {cost1:.4f}, a field common to all frames "
                           f"{cost_sh:.4f}: not a per-frame error")
    return done(final, "ok")
