"""Per-frame depth correction richer than one scale (issue 12): a low-order field per frame, fitted jointly over a
submap's frames from dense depth transfers with the known poses, gated on held-out pairs and pixels.

A GFM's depth error is not only a per-frame scale: a smooth tilt across the image, an affine shift, a
low-frequency warp leave errors that one scale per frame cannot remove. After frame-scale optimization
(depth ``d`` already multiplied by the frame scales, metres), frame i's depth becomes

    d'_i(u) = d_i(u) * exp(c_i + sum_k theta_ik * B_k(u)) + e_i * m_i

with ``B_k`` a low-order basis of the centred image coordinates ``x = (u - (w-1)/2) / (w/2)``,
``y = (v - (h-1)/2) / (h/2)`` (about [-1, 1]): ``tilt`` = (x, y), ``quadratic`` = (x, y, x^2 - 1/3, y^2 - 1/3,
x*y), ``grid`` = the bilinear hats of a ``GRID_X`` x ``GRID_Y`` lattice of nodes over the image (a smooth warp of
up to ~1.5 cycles per image, local: a node without overlapping data stays at its prior 0); ``c_i`` a log-scale
refinement (folded into the frame scale by the caller), ``e_i`` an optional shift as a fraction of the frame's
median depth ``m_i`` (``*_shift`` modes). Mode ``tilt_metric_grid`` runs ``tilt_metric`` and, in a submap where
that corrects no frame, the ``grid`` field with the same gates (``_tilt_then_grid``).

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

Absolute part (mode ``tilt_metric``): the gauge above leaves the field common to the submap's frames (its mean
log-scale C and mean tilt A, B) as frame opt left it, and frame opt's scales are biased where the matches sit on
one side of a tilted frame. ``fit_common_mode`` fits ``exp(C + A x + B y)``, shared by all frames, to the sparse
feature matches: each match triangulated with the poses (midpoint), both ends compared with the corrected depth
there, each end weighted by its triangulation uncertainty (parallax and range ratio, the matches' own
localization noise read from their epipolar distances: short baselines weigh little), Huber, outliers rejected.
It runs only where the relative part accepted a tilt, and is gated like it: cross-validation over two folds of
the match pairs, a posterior standard deviation of every coefficient (``COMMON_MAX_STD``), plausibility, and no
common quadratic field that explains the matches better (a lens-like radial warp). The record says why it was or
was not applied (``diagnostics["common"]``).

Where the relative part accepted nothing (no frame needs a tilt), the common log-scale C alone is fitted from the
same ends (``scale_only``): frame opt removes the scale differences between a submap's frames but holds their mean
at the depth source's (its mean anchor), so a scale error the frames share (a metric GFM's per-scene bias) stays
unless the baselines correct it. Gates beyond the ones above: the source's scale as the baselines see it (C plus
the mean log-scale frame opt gave, ``moved``) must be ``COMMON_SCALE_MIN_Z`` uncertainties off 0, the uncertainty
being the larger of the posterior std and a leave-one-frame-out jackknife, with the ``COMMON_SCALE_SYSTEMATIC``
floor in quadrature (the focal length's calibration); neither a common tilt nor one scale per frame may
explain held-out match pairs clearly better; a posterior std up to ``COMMON_SCALE_MAX_STD`` only where frame opt
did not pin the submap's common scale for too little parallax. With C, a common inverse-depth shift b is fitted
(``1 / d' = e^-C (1 / d + b)``, ``DepthCorrection.inv_shift``: a source's affine error in disparity, a bias growing
with range that one scale leaves at every depth but one) and kept where it lowers the held-out pairs' cost by
``COMMON_SHIFT_MARGIN`` against C alone, is ``COMMON_SHIFT_MIN_Z`` uncertainties (posterior std, jackknife) off 0
and stretches no matched depth by more than ``1 / COMMON_SHIFT_MIN_DENOM``; the other gates then judge (C, b).
A significant C less certain than trusted is applied shrunk by its uncertainty (``COMMON_SCALE_SHRINK``); C undoing
a common move of frame opt's counts as significant at a higher bar (``COMMON_SCALE_OWN_Z``); and where the relative
part accepted tilts but the common tilt is refused, the scale alone is fitted (``COMMON_SCALE_WHERE_TILT_REFUSED``).

Cost (6 frames, ~3000 samples per transfer; the transfers of a pair list in one batch, the correction evaluated
only at the samples and their landing pixels, samples that cannot land left out, every fit's first iteration
shared): about 0.25 s of one core per accepted submap at 252 px and 0.23 s at 504 px (0.34 / 0.43 s before),
0.11 / 0.15 s when gate (1) rejects (docs/benchmarks.md, "Per-frame depth correction", Cost). Where nothing can pay
off (sensor depth, exact depth, errors of another form) the adequacy pre-check (``ADEQUACY_PRECHECK``, ``QUICK_RATIO``)
stops after the first transfers and one Gauss-Newton step: 0.16 -> 0.07 s per rejected submap, the same decisions
(docs/benchmarks.md, "Cost per 6-frame submap", issue-12 cost subsection). numpy only, no loop per pixel.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np

from scarf_service.engine.consistency import MIN_Z, OCCLUSION_LOG, sample_stride
from scarf_service.engine.frame_scale import PairMatches
from scarf_service.errors import InvalidInputError

Mode = Literal["off", "tilt", "tilt_metric", "tilt_metric_grid", "tilt_shift", "quadratic", "quadratic_shift",
               "grid"]
MODES: tuple[str, ...] = ("off", "tilt", "tilt_metric", "tilt_metric_grid", "tilt_shift", "quadratic",
                          "quadratic_shift", "grid")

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
PRIOR_SIGMA = {"c": 0.05, "lin": 0.03, "quad": 0.02, "shift": 0.03, "grid": 0.005}
"""Priors toward no correction: log-scale refinement, linear and quadratic coefficients (log units at the image
border), shift (fraction of the median depth), a node of the ``grid`` field (log units; measured on 4 captured
room affine_warp submaps, pixels within 3 cm: fitted without gates, 2 % moved them by -0.5..+16 points, 1 % and
0.5 % by +1..+18; with the gates 1 % lost 3.4 and 5.9 points on two of them, 0.5 % at most 1.8)."""
GRID_ITERATIONS = 2
"""Gauss-Newton iterations of a ``grid`` fit (the field is nearly linear in its nodes once the first transfer is
done; on the captured seed-1 submaps 2 iterations gave the same pixels within 3 cm as 3, +-1 point, for ~10 % less
CPU)."""
QUICK_RATIO = 0.65
"""The pre-check stops after its fit's first Gauss-Newton step where the held-out median |r| is still above this
fraction of the uncorrected one (the converged fit must reach ``MAX_ADEQUATE_RATIO``). Measured on 128 captured
held-out submaps at 252 px (room, rotation, flat, closeup x gfm_tilt, heavy_tail, affine_warp, exact, seeds 0-1): the
first step's ratio is within 0.06 of the converged one (0.600 -> 0.544 at most), every accepted submap has one of at
most 0.49; 7-Scenes Kinect submaps 0.84-0.98."""
ADEQUACY_PRECHECK = True
"""Every mode tests the adequacy (gate (3)) on a fit of all frames before the per-frame cross-validation, and stops
there where it fails (exact or sensor depth: the costly fold fits are not run). The gates' refit frees at most these
frames, so a field that explains less than half of the held-out residual with all of them free does not pass gate
(3) after the cross-validation either; where the cross-validation keeps every frame, that refit is this fit (reused,
not run again). First for mode ``grid`` (commit fc399b9), then for every mode (issue 12's cost: 7-Scenes Kinect
submaps at 504 px fail gate (3) with ratios 0.86-1.0 after 0.17 s of fold fits)."""
GRID_X, GRID_Y = 5, 4
"""Nodes of the ``grid`` field across / down the image (bilinear hats, the outer nodes on the border pixels): a
warp of up to ~1.5 cycles per image has about 3 nodes per cycle."""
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
FIT_SUBSAMPLE = 1
"""The Gauss-Newton fits use one in this many of the non-held samples (diagonal stripes of the grid cells); the
gates' evaluations use all of them. 1 (all): with 2 or 3 the stage took 0.20-0.23 s instead of 0.25 s per
accepted submap, but the held-out room seed 2 (gfm_tilt) lost 2 corrected frames and 8-9 points of precision
(docs/benchmarks.md, "Per-frame depth correction", Cost)."""
REACH_LOG = 0.5
"""Samples that land outside frame j (behind it, or beyond one image border by more than a pixel) for every
depth within this log factor of the input are left out of the transfers (a projected ray segment); a correction
beyond it at any sample (checked at every transfer) falls back to all samples."""


def basis_names(mode: str) -> list[str]:
    """Names of the field's basis functions for ``mode`` (without the constant and the shift)."""
    if mode.startswith("tilt"):
        return ["x", "y"]
    if mode.startswith("quadratic"):
        return ["x", "y", "xx", "yy", "xy"]
    if mode == "grid":
        return [f"n{ix}_{iy}" for iy in range(GRID_Y) for ix in range(GRID_X)]
    raise InvalidInputError(f"unknown depth correction mode {mode!r}; expected one of {MODES[1:]}")


def basis(uv: np.ndarray, h: int, w: int, mode: str) -> np.ndarray:
    """Basis functions at pixels ``uv`` ``(M, 2)`` (x right, y down, pixels of an ``(h, w)`` image) -> ``(M, K)``
    float64, centred image coordinates (about [-1, 1]); quadratic terms minus their mean over the image; ``grid``:
    the bilinear hat of every node of a ``GRID_X`` x ``GRID_Y`` lattice (node (0, 0) at pixel (0, 0), the last at
    (w - 1, h - 1); the hats sum to 1 at every pixel)."""
    if mode == "grid":  # the 4 nodes of each pixel's cell and their bilinear weights, scattered
        gx = np.clip(uv[:, 0] / max(w - 1, 1), 0.0, 1.0) * (GRID_X - 1)
        gy = np.clip(uv[:, 1] / max(h - 1, 1), 0.0, 1.0) * (GRID_Y - 1)
        ix = np.minimum(gx.astype(np.int64), GRID_X - 2)
        iy = np.minimum(gy.astype(np.int64), GRID_Y - 2)
        fx, fy = gx - ix, gy - iy
        out = np.zeros((len(uv), GRID_Y * GRID_X))
        rows = np.arange(len(uv))
        node = iy * GRID_X + ix
        out[rows, node] = (1 - fx) * (1 - fy)
        out[rows, node + 1] = fx * (1 - fy)
        out[rows, node + GRID_X] = (1 - fx) * fy
        out[rows, node + GRID_X + 1] = fx * fy
        return out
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
    removed; reason: "ok", or why nothing was corrected; seconds: wall time of the stage; inv_shift ``(N,)`` b_i, a
    shift of the inverse depth (1/m) applied last, to the scaled depth: ``1 / d' = 1 / d + b_i`` (the common stage's
    range term).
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
    inv_shift: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if len(self.inv_shift) != len(self.log_scale):  # none given: no shift
            self.inv_shift = np.zeros(len(self.log_scale))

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
        b = self.inv_shift
        if np.any(b != 0):  # 1 / d' = 1 / d + b: where 1 + b d falls to INV_SHIFT_MIN_DENOM the depth is dropped
            den = 1.0 + b[:, None, None] * out
            out = np.where(den > INV_SHIFT_MIN_DENOM, out / np.maximum(den, INV_SHIFT_MIN_DENOM), 0.0)
        return np.where((depth > 0) & (out > 0), out, 0.0).astype(np.float32)

    def undo(self, depth: np.ndarray) -> np.ndarray:
        """The inverse of ``apply(..., with_scale=False)``: depth ``(N, h, w)`` metres as it was before the field
        (the caller divides by the frame scales after)."""
        _, h, w = depth.shape
        d = np.asarray(depth, np.float64)
        b = self.inv_shift
        if np.any(b != 0):
            den = 1.0 - b[:, None, None] * d
            d = np.where(den > 0, d / np.maximum(den, 1e-12), 0.0)
        out = (d - (self.shift * self.median_depth)[:, None, None]) / self.field(h, w)
        return np.where((depth > 0) & (out > 0), out, 0.0).astype(np.float32)

    def summary(self) -> dict:
        """JSON-able record: mode, per frame the coefficients, shift, log-scale refinement, accepted, gain."""
        return {"mode": self.mode, "reason": self.reason, "applied": self.applied,
                "basis": basis_names(self.mode), "coeffs": self.coeffs.tolist(), "log_scale": self.log_scale.tolist(),
                "shift": self.shift.tolist(), "inv_shift": self.inv_shift.tolist(),
                "median_depth": self.median_depth.tolist(), "accepted": self.accepted.tolist(),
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
                               accepted=np.asarray(d["accepted"], bool), reason=d.get("reason", "ok"),
                               inv_shift=np.asarray(d.get("inv_shift") or np.zeros(len(d["log_scale"])),
                                                    np.float64))


def none_correction(n: int, mode: str, median_depth: np.ndarray | None = None, reason: str = "off") -> DepthCorrection:
    """The identity correction of ``n`` frames."""
    k = len(basis_names(mode))
    return DepthCorrection(mode=mode, log_scale=np.zeros(n), coeffs=np.zeros((n, k)), shift=np.zeros(n),
                           median_depth=np.ones(n) if median_depth is None else median_depth,
                           accepted=np.zeros(n, bool), reason=reason)


def _params(n: int, k: int, shift: bool) -> int:
    return 1 + k + int(shift)


def _unpack(theta: np.ndarray, mode: str, n: int, k: int, use_shift: bool, med: np.ndarray,
            accepted: np.ndarray) -> DepthCorrection:
    sh = theta[:, 1 + k] if use_shift else np.zeros(n)
    return DepthCorrection(mode=mode, log_scale=theta[:, 0].copy(), coeffs=theta[:, 1:1 + k].copy(),
                           shift=np.asarray(sh, np.float64).copy(), median_depth=med, accepted=accepted.copy(),
                           reason="ok")


@dataclass
class _Residuals:
    """Residuals of a list of Q ordered pairs at given parameters, flattened over the pairs' M samples: q ``(M,)``
    the sample's pair (index into the list), i / j ``(M,)`` its source / target frame, r ``(M,)``
    ``log z_ij - log d'_j(u_j)``, Bi ``(M, 5)`` the quadratic basis at the sample in frame i, Bj ``(M, 5)`` at its
    sub-pixel landing point in j, g ``(M,)`` ``(z_ij - t_z) / z_ij``, di / dj ``(M,)`` d'_i / d'_j at both ends
    (metres), held ``(M,)`` bool (never fitted), fit ``(M,)`` bool (used by the fits: not held, in
    ``FIT_SUBSAMPLE``'s subset)."""

    n_pairs: int
    q: np.ndarray
    i: np.ndarray
    j: np.ndarray
    r: np.ndarray
    Bi: np.ndarray
    Bj: np.ndarray
    g: np.ndarray
    di: np.ndarray
    dj: np.ndarray
    held: np.ndarray
    fit: np.ndarray

    def take(self, m: np.ndarray) -> _Residuals:
        """The samples selected by ``m`` (bool or index array)."""
        return _Residuals(self.n_pairs, self.q[m], self.i[m], self.j[m], self.r[m], self.Bi[m], self.Bj[m],
                          self.g[m], self.di[m], self.dj[m], self.held[m], self.fit[m])

    def touching(self, f: int) -> np.ndarray:
        """|r| ``(m,)`` of the samples of the pairs touching frame ``f``, occlusions (``OCCLUSION_LOG``) left out."""
        a = np.abs(self.r[(self.i == f) | (self.j == f)])
        return a[a < OCCLUSION_LOG]


@dataclass(frozen=True)
class _Layout:
    """The samples of a list of Q ordered pairs, concatenated (M in all): q, src (index into ``_Transfers``'s
    samples of all frames), i, j ``(M,)``; ray ``(3, M)`` the sample's ray rotated into camera j (``R_ji`` times
    the ray with camera-z 1), t ``(3, M)`` ``t_ji``; intr ``(4, M)`` fx, fy, cx, cy of frame j; z0 ``(M,)`` the
    input depth at the sample (float32, metres), B ``(M, 5)`` its quadratic basis, held / fit ``(M,)`` (see
    ``_Residuals``)."""

    q: np.ndarray
    src: np.ndarray
    i: np.ndarray
    j: np.ndarray
    ray: np.ndarray
    t: np.ndarray
    intr: np.ndarray
    z0: np.ndarray
    B: np.ndarray
    held: np.ndarray
    fit: np.ndarray


def _corrected(d0: np.ndarray, B: np.ndarray, th: np.ndarray, k: int, use_shift: bool, med: np.ndarray
               ) -> np.ndarray:
    """``DepthCorrection.apply`` at single pixels: input depth d0 ``(M,)`` float32 metres, basis there ``(M, >= k)``,
    parameters ``(M, P)`` (c, k coefficients, [shift]) of each pixel's frame, med ``(M,)`` its median depth ->
    corrected depth ``(M,)`` float64 of float32 values, 0 where the input or the result is not positive (as
    ``apply``, which rounds to float32)."""
    mult = np.exp((B[:, :k] * th[:, 1:1 + k]).sum(axis=1)) * np.exp(th[:, 0])
    out = d0 * mult
    if use_shift:
        out = out + th[:, 1 + k] * med
    return np.where((d0 > 0) & (out > 0), out, 0.0).astype(np.float32).astype(np.float64)


def _group_median(x: np.ndarray, g: np.ndarray, n_groups: int) -> np.ndarray:
    """Median of ``x`` ``(M,)`` per group ``g`` ``(M,)`` in [0, n_groups) -> ``(n_groups,)`` (nan where empty);
    the same value as ``np.median`` of each group (``g`` sorted: one ``np.median`` per run of it)."""
    if len(g) and np.any(np.diff(g) < 0):
        order = np.argsort(g, kind="stable")
        x, g = x[order], g[order]
    cnt = np.bincount(g, minlength=n_groups)
    end = np.cumsum(cnt)
    out = np.full(n_groups, np.nan)
    for q in np.flatnonzero(cnt):
        out[q] = float(np.median(x[end[q] - cnt[q]:end[q]]))
    return out


def _sample_basis(uv: np.ndarray, h: int, w: int, mode: str) -> np.ndarray:
    """The basis columns kept per sample ``(M, W)``: the quadratic basis (5; its first 2 are the tilt's), followed
    for mode ``grid`` by the grid's hats (the shared-field alternative of the gate is quadratic in every mode)."""
    q = basis(uv, h, w, "quadratic")
    return np.concatenate([q, basis(uv, h, w, "grid")], axis=1) if mode == "grid" else q


def _field_offset(mode: str, k: int) -> int:
    """First column of the field's k basis functions in the samples' basis (``_sample_basis``): the grid's hats
    follow the 5 quadratic columns; every other field (and the quadratic shared field of mode grid) starts at 0."""
    return 5 if mode == "grid" and k == GRID_X * GRID_Y else 0


class _Transfers:
    """The sampled pixels of every frame (every ``stride``-th row and column of ``valid``), their rays, basis and
    held-out flags, computed once; ``transfer`` moves the corrected depth of many pairs' samples into their target
    frames in one batch (what ``consistency.transfer_depth`` does per pair), the correction evaluated only at the
    samples and at their landing pixels (never on whole images). depth ``(N, h, w)`` float32 metres (the input,
    uncorrected), valid ``(N, h, w)``, K ``(N, 3, 3)``, T ``(N, 4, 4)`` camera-to-world."""

    def __init__(self, depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T: np.ndarray, stride: int,
                 mode: str) -> None:
        self.n, self.h, self.w = valid.shape
        self.depth = depth.reshape(-1)
        self.valid = valid.reshape(-1)
        self.K, self.T, self.mode, self.stride = K, T, mode, stride
        grid = np.zeros((self.h, self.w), bool)
        grid[stride // 2::stride, stride // 2::stride] = True
        flat, rays, B, held = [], [], [], []
        for i in range(self.n):
            f = np.flatnonzero(grid & valid[i])
            v, u = np.divmod(f, self.w)
            Ki = K[i]
            flat.append(f)
            rays.append(np.stack([(u - Ki[0, 2]) / Ki[0, 0], (v - Ki[1, 2]) / Ki[1, 1], np.ones(len(f))]))
            B.append(_sample_basis(np.stack([u, v], axis=1).astype(np.float64), self.h, self.w, mode))
            held.append(((u // stride) + 2 * (v // stride)) % HOLDOUT_MOD == 0)
        sizes = np.array([len(f) for f in flat])
        self.offset = np.concatenate([[0], np.cumsum(sizes)])
        self.frame = np.repeat(np.arange(self.n), sizes)
        self.z0 = depth.reshape(self.n, -1)[self.frame, np.concatenate(flat)]
        self.rays = rays
        self.B = np.concatenate(B)
        self.held = np.concatenate(held)
        cell = np.concatenate([(f // self.w) // stride + (f % self.w) // stride for f in flat])
        self.fit = ~self.held & (cell % FIT_SUBSAMPLE == 0)
        self._pieces: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._layouts: dict[tuple[tuple[tuple[int, int], ...], bool, bool], _Layout] = {}

    def _piece(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Pair (i, j): frame i's rays rotated into camera j ``(3, S_i)`` and ``t_ji`` ``(3,)`` (cached)."""
        if (i, j) not in self._pieces:
            Rj = self.T[j, :3, :3].T
            self._pieces[(i, j)] = (Rj @ self.T[i, :3, :3] @ self.rays[i], Rj @ (self.T[i, :3, 3] - self.T[j, :3, 3]))
        return self._pieces[(i, j)]

    def layout(self, pairs: Sequence[tuple[int, int]], fit_only: bool = False, reach: bool = True) -> _Layout:
        """The concatenated samples of ``pairs`` (only those the fits use where ``fit_only``; only those that can
        land in frame j (``REACH_LOG``) where ``reach``; cached per list): slices of the layout of every ordered
        pair, which is built once."""
        key = tuple((int(i), int(j)) for i, j in pairs)
        if (key, fit_only, reach) in self._layouts:
            return self._layouts[(key, fit_only, reach)]
        every = tuple((i, j) for i in range(self.n) for j in range(self.n) if i != j)
        if (every, fit_only, reach) not in self._layouts:
            self._layouts[(every, fit_only, reach)] = self._build(every, fit_only, reach)
        M = self._layouts[(every, fit_only, reach)]
        cnt = np.bincount(M.q, minlength=len(every))
        end = np.cumsum(cnt)
        pos = {p: (int(end[n] - cnt[n]), int(end[n])) for n, p in enumerate(every)}
        segs = [pos[p] for p in key]
        sizes = np.array([e - b for b, e in segs], np.int64)

        def cat(x: np.ndarray) -> np.ndarray:
            return np.concatenate([x[..., b:e] for b, e in segs], axis=-1) if segs else x[..., :0]

        lay = _Layout(np.repeat(np.arange(len(key)), sizes), cat(M.src), cat(M.i), cat(M.j), cat(M.ray), cat(M.t),
                      cat(M.intr), cat(M.z0), np.concatenate([M.B[b:e] for b, e in segs]) if segs else M.B[:0],
                      cat(M.held), cat(M.fit))
        self._layouts[(key, fit_only, reach)] = lay
        return lay

    def _build(self, key: tuple[tuple[int, int], ...], fit_only: bool, reach: bool) -> _Layout:
        pi = np.array([p[0] for p in key], np.int64)
        pj = np.array([p[1] for p in key], np.int64)
        sizes = self.offset[pi + 1] - self.offset[pi]
        src = np.concatenate([np.arange(self.offset[i], self.offset[i + 1]) for i in pi])
        q = np.repeat(np.arange(len(key)), sizes)
        pieces = [self._piece(i, j) for i, j in key]
        ray = np.concatenate([r for r, _ in pieces], axis=1)
        t = np.repeat(np.array([t for _, t in pieces]).reshape(-1, 3), sizes, axis=0).T
        Kj = self.K[pj]
        intr = np.repeat(np.stack([Kj[:, 0, 0], Kj[:, 1, 1], Kj[:, 0, 2], Kj[:, 1, 2]], axis=1), sizes, axis=0).T
        keep = self.fit[src] if fit_only else np.ones(len(src), bool)
        if reach:  # the ray segment between the depth factors exp(-+REACH_LOG) misses frame j entirely
            out = np.zeros(len(src), bool)
            ends = []
            for f in (np.exp(-REACH_LOG), np.exp(REACH_LOG)):
                P = ray * (self.z0[src] * f) + t
                with np.errstate(divide="ignore", invalid="ignore"):
                    ends.append((P[2] > MIN_Z, intr[0] * P[0] / P[2] + intr[2], intr[1] * P[1] / P[2] + intr[3]))
            (fa, ua, va), (fb, ub, vb) = ends
            both = fa & fb
            out |= ~fa & ~fb & (ray[2] * self.z0[src] * np.exp(REACH_LOG) + t[2] <= MIN_Z) & \
                (ray[2] * self.z0[src] * np.exp(-REACH_LOG) + t[2] <= MIN_Z)
            out |= both & (((ua < -1) & (ub < -1)) | ((ua > self.w) & (ub > self.w))
                           | ((va < -1) & (vb < -1)) | ((va > self.h) & (vb > self.h)))
            keep &= ~out
        src, q = src[keep], q[keep]
        return _Layout(q, src, self.frame[src], pj[q], ray[:, keep], t[:, keep], intr[:, keep], self.z0[src],
                       self.B[src], self.held[src], self.fit[src])

    def transfer(self, pairs: Sequence[tuple[int, int]], theta: np.ndarray, k: int, use_shift: bool,
                 med: np.ndarray, raw_i: np.ndarray | None = None, raw_j: np.ndarray | None = None,
                 width: int | None = None, fit_only: bool = False) -> _Residuals:
        """Residuals of ``pairs`` (Q ordered frame pairs) with every frame's correction parameters ``theta``
        ``(N, P)`` (c, k coefficients of the quadratic basis' first k, [shift]), med ``(N,)`` the frames' median
        depths (metres); ``raw_i`` / ``raw_j`` ``(Q,)`` bool: the pair's source / target frame without its
        correction (leave-one-out); ``width`` the basis columns returned (default: 5 where k > 2, else 2);
        ``fit_only``: only the samples the fits use. Only samples landing in front of frame j, inside it, on a
        valid pixel."""
        off = _field_offset(self.mode, k)
        width = width or (self.B.shape[1] if self.mode == "grid" else (5 if k > 2 else 2))
        if np.any(theta):
            z_all = _corrected(self.z0, self.B[:, off:], theta[self.frame], k, use_shift, med[self.frame])
        else:  # no correction: _corrected would return the input (float32 values, all positive)
            z_all = self.z0.astype(np.float64)
        moved = z_all[z_all > 0] / self.z0[z_all > 0]
        reach = not len(moved) or bool(np.max(np.abs(np.log(moved))) <= REACH_LOG)
        L = self.layout(pairs, fit_only, reach)
        z = z_all[L.src]
        if raw_i is not None and raw_i.any():
            z = np.where(raw_i[L.q], L.z0.astype(np.float64), z)
        P = L.ray * z + L.t
        zj = P[2]
        front = (zj > MIN_Z) & (z > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            uj = np.where(front, L.intr[0] * P[0] / zj + L.intr[2], -1.0)
            vj = np.where(front, L.intr[1] * P[1] / zj + L.intr[3], -1.0)
        ui, vi = np.rint(uj).astype(np.int64), np.rint(vj).astype(np.int64)
        inb = front & (ui >= 0) & (ui < self.w) & (vi >= 0) & (vi < self.h)
        tgt = L.j * (self.h * self.w) + np.where(inb, vi * self.w + ui, 0)
        sel = np.flatnonzero(inb & self.valid[tgt])
        fj = L.j[sel]
        th_j = theta[fj]
        if raw_j is not None and raw_j.any():
            th_j = np.where(raw_j[L.q[sel]][:, None], 0.0, th_j)
        if np.any(th_j):
            Bt = basis(np.stack([ui[sel], vi[sel]], axis=1).astype(np.float64), self.h, self.w,
                       "grid" if off else ("quadratic" if k > 2 else "tilt"))
            dj = _corrected(self.depth[tgt[sel]], Bt, th_j, k, use_shift, med[fj])
        else:  # valid target pixels have positive float32 depth: _corrected would return it unchanged
            dj = self.depth[tgt[sel]].astype(np.float64)
        good = dj > 0
        sel, dj = sel[good], dj[good]
        zo = zj[sel]
        uv_j = np.stack([uj[sel], vj[sel]], axis=1)
        Bj = (_sample_basis(uv_j, self.h, self.w, self.mode) if self.mode == "grid"
              else basis(uv_j, self.h, self.w, "quadratic" if width > 2 else "tilt"))
        return _Residuals(len(pairs), L.q[sel], L.i[sel], L.j[sel], np.log(zo / dj), L.B[sel, :width], Bj,
                          (zo - L.t[2, sel]) / zo, z[sel], dj, L.held[sel], L.fit[sel])

    def residuals(self, theta: np.ndarray, pairs: Sequence[tuple[int, int]], k: int, use_shift: bool,
                  med: np.ndarray, width: int | None = None, fit_only: bool = False) -> _Residuals:
        """Residuals of ``pairs`` with every frame's parameters ``theta`` ``(N, P)``."""
        return self.transfer(pairs, theta, k, use_shift, med, width=width, fit_only=fit_only)


def _subset(res: _Residuals, res_pairs: Sequence[tuple[int, int]], pairs: Sequence[tuple[int, int]]) -> _Residuals:
    """The samples of ``res`` (computed for ``res_pairs``) that belong to ``pairs``, re-indexed into ``pairs``
    (which must keep ``res_pairs``' order for the samples to stay grouped by pair)."""
    pos = {p: n for n, p in enumerate(pairs)}
    qmap = np.array([pos.get(p, -1) for p in res_pairs], np.int64)
    out = res.take(qmap[res.q] >= 0)
    out.q = qmap[out.q]
    out.n_pairs = len(pairs)
    return out


def _held_cost(res: _Residuals, n: int) -> tuple[float, np.ndarray]:
    """Held-out median |r| of all pairs and per frame (pairs touching it), occlusions (|r| >= OCCLUSION_LOG)
    left out -> (all, (N,) per frame; nan where a frame has none)."""
    a = np.abs(res.r)
    m = res.held & (a < OCCLUSION_LOG)
    tot = float(np.median(a[m])) if m.any() else float("nan")
    pf = np.full(n, np.nan)
    for f in range(n):
        mf = m & ((res.i == f) | (res.j == f))
        if mf.any():
            pf[f] = float(np.median(a[mf]))
    return tot, pf


def _fit(tr: _Transfers, pairs: list[tuple[int, int]], med: np.ndarray, locked: np.ndarray,
         shared: bool = False, first: _Residuals | None = None, stop_after: int | None = None,
         resume: tuple[dict, _Residuals] | None = None) -> tuple[np.ndarray, dict]:
    """Gauss-Newton over all frames' parameters ``(N, P)`` of ``tr.mode``: per frame (default; ``locked`` frames
    stay at 0, the mean of every parameter over the free frames is held at 0: the submap's common scale and field
    stay those of the frame scales), or ``shared``: per frame only the log-scale (mean held at 0) and ONE field of
    ``tr.mode``'s basis common to all frames (the alternative model of the gate: a bias of the depth source the
    same in every frame; basis ``SHARED_MODE``). All pairs' transfers in one batch per iteration; ``first``: the
    residuals of ``pairs`` at no correction where the caller has them (the first iteration's). ``stop_after``: return
    after that many iterations; ``resume``: (the info of such a call, the residuals of ``pairs`` at its theta): go on
    from there, the same iterations as one uninterrupted call. -> (theta ``(N, P)``, info: iterations, sigma, used;
    phi and "done" (converged or out of iterations) for ``resume``)."""
    n = tr.n
    mode = SHARED_MODE if shared else tr.mode
    k = len(basis_names(mode))
    use_shift = mode.endswith("_shift")
    P = _params(n, k, use_shift)
    field_prior = ([PRIOR_SIGMA["grid"]] * k if mode == "grid"
                   else [PRIOR_SIGMA["lin"]] * 2 + [PRIOR_SIGMA["quad"]] * (k - 2))
    off = _field_offset(tr.mode, k)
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
    info: dict = {"iterations": 0, "sigma": None, "used": 0, "phi": phi, "done": False}
    it0 = 0
    if resume is not None:
        info, first = dict(resume[0]), resume[1]
        phi = info["phi"]
        theta = (M @ phi).reshape(n, P)
        if not shared:
            theta[locked] = 0.0
        it0 = info["iterations"]
        if info["done"]:
            return theta, info
    Q = len(pairs)
    cols = np.arange(P)
    n_iter = GRID_ITERATIONS if mode == "grid" else ITERATIONS
    info["done"] = True  # unless stop_after ends the loop below
    for it in range(it0, n_iter):
        if stop_after is not None and it - it0 >= stop_after:
            info["done"] = False
            break
        res = (first if it == it0 and first is not None
               else tr.residuals(theta, pairs, k, use_shift, med, fit_only=True))
        fit = res.fit
        if fit.sum() < MIN_PAIR_SAMPLES:
            break
        # robust scale and occlusion test around each pair's median (a frame far off in scale is not an outlier)
        centre = np.nan_to_num(_group_median(res.r[fit], res.q[fit], Q), nan=0.0)
        dev = np.abs(res.r - centre[res.q])
        rr = dev[fit]
        rr = rr[rr < OCCLUSION_LOG]
        if len(rr) < MIN_PAIR_SAMPLES:
            break
        sigma = max(MIN_SIGMA, 1.4826 * float(np.median(rr)))
        m = fit & (dev < min(OCCLUSION_LOG, REJECT_SIGMAS * sigma))
        cnt = np.bincount(res.q[m], minlength=Q)
        m &= cnt[res.q] >= MIN_PAIR_SAMPLES
        if not m.any():
            break
        sel = np.flatnonzero(m)
        a, r, sq = dev[sel] / sigma, res.r[sel], res.q[sel]
        # d log d' / d theta at both ends: (1, B, m/d') with the multiplicative part's share (d' - e m) / d'
        one = np.ones((len(sel), 1))
        mi = np.concatenate([one, res.Bi[sel, off:off + k]], axis=1)
        mj = np.concatenate([one, res.Bj[sel, off:off + k]], axis=1)
        if use_shift:
            si, sj, di, dj = res.i[sel], res.j[sel], res.di[sel], res.dj[sel]
            shi, shj = theta[si, -1] * med[si], theta[sj, -1] * med[sj]
            mi = np.concatenate([mi * ((di - shi) / di)[:, None], (med[si] / di)[:, None]], 1)
            mj = np.concatenate([mj * ((dj - shj) / dj)[:, None], (med[sj] / dj)[:, None]], 1)
        wgt = np.where(a <= HUBER_K, 1.0, HUBER_K / np.maximum(a, 1e-12))
        wgt *= np.minimum(1.0, PAIR_EFFECTIVE / cnt[sq]) / sigma ** 2
        # per pair, the (2P, 2P) block of [J_i J_j]^T W [J_i J_j] and its part of b, scattered into H
        G = np.concatenate([res.g[sel, None] * mi, -mj], axis=1)
        Gw = G * wgt[:, None]
        H = np.zeros((n * P, n * P))
        b = np.zeros(n * P)
        end = np.cumsum(np.bincount(sq, minlength=Q))
        for pq in np.flatnonzero(cnt >= MIN_PAIR_SAMPLES):
            sl = slice(end[pq] - cnt[pq], end[pq])
            idx = np.concatenate([pairs[pq][0] * P + cols, pairs[pq][1] * P + cols])
            H[np.ix_(idx, idx)] += Gw[sl].T @ G[sl]
            b[idx] += Gw[sl].T @ r[sl]
        used = len(sel)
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
        info = {"iterations": info["iterations"] + 1, "sigma": sigma, "used": used, "phi": phi, "done": True}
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




def _median(xs: list[np.ndarray]) -> float:
    v = np.concatenate(xs) if xs else np.zeros(0)
    return float(np.median(v)) if len(v) else float("nan")


def _fit_relative(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                  mode: str = "tilt", *, pairs: list[tuple[int, int]] | None = None,
                  min_gain: float = DEFAULT_MIN_GAIN) -> DepthCorrection:
    """Fit and gate the per-frame correction of a submap's depth from the dense transfers (relative: the mean over
    the frames of every parameter held at 0).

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
    P = _params(n, k, use_shift)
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
    tr = _Transfers(depth, valid, K, T, stride, mode)

    def res_of(theta: np.ndarray, prs: list[tuple[int, int]]) -> _Residuals:
        return tr.residuals(theta, prs, k, use_shift, med)

    all_pairs = list(pairs)
    base = tr.residuals(np.zeros((n, P)), all_pairs, k, use_shift, med,
                        width=tr.B.shape[1])  # every fit's first iteration (and the shared field's)

    def first(prs: list[tuple[int, int]]) -> _Residuals:
        return _subset(base, all_pairs, prs)

    counts = np.bincount(base.q, minlength=len(pairs))
    pairs = [p for p, c in zip(pairs, counts, strict=True) if c >= MIN_PAIR_SAMPLES]
    cost0, pf0 = _held_cost(base, n)
    ident.residual_before = ident.residual_after = cost0
    if not np.isfinite(cost0) or not pairs:
        return done(ident, "no overlapping pairs")
    seen = np.zeros(n, bool)
    for i, j in pairs:
        seen[[i, j]] = True

    pre: tuple[np.ndarray, dict, float, np.ndarray] | None = None  # the all-frames fit: theta, info, held costs
    precheck: dict = {}
    if ADEQUACY_PRECHECK:
        # adequacy first, with every frame free: the gates' refit below frees at most these frames, so a field that
        # explains less than half of the held-out residual here will not pass gate (3) there either
        # (its first Gauss-Newton step alone already tells most submaps with nothing to correct: QUICK_RATIO)
        th_all, info = _fit(tr, pairs, med, ~seen, first=first(pairs), stop_after=1)
        res_all = res_of(th_all, pairs)
        cost_quick, pf_pre = _held_cost(res_all, n)
        precheck = {"quick_ratio": cost_quick / cost0 if cost0 > 0 else float("nan")}
        if not (cost_quick <= QUICK_RATIO * cost0):
            ident.diagnostics = {"iterations": info["iterations"], "stride": stride, "pairs": len(pairs),
                                 "rejected_residual_after": cost_quick, "precheck": precheck}
            return done(ident, f"held-out residual {cost0:.4f} -> {cost_quick:.4f} with every frame free after one "
                               "step: the model explains too little of it")
        if not info["done"]:
            th_all, info = _fit(tr, pairs, med, ~seen, resume=(info, res_all))
            res_all = res_of(th_all, pairs)
        cost_pre, pf_pre = _held_cost(res_all, n)
        precheck["ratio"] = cost_pre / cost0 if cost0 > 0 else float("nan")
        pre = (th_all, info, cost_pre, pf_pre)
        if not (cost_pre <= MAX_ADEQUATE_RATIO * cost0):
            ident.diagnostics = {"iterations": info["iterations"], "stride": stride, "pairs": len(pairs),
                                 "rejected_residual_after": cost_pre, "precheck": precheck}
            return done(ident, f"held-out residual {cost0:.4f} -> {cost_pre:.4f} with every frame free: the model "
                               "explains too little of it")
    # cross-validation over pair folds, leave-one-frame-out
    fit_r: list[list[np.ndarray]] = [[] for _ in range(n)]
    loo_r: list[list[np.ndarray]] = [[] for _ in range(n)]
    iters = 0
    fold_theta = []
    for fit_pairs, eval_pairs in (pair_folds(pairs, n), pair_folds(pairs, n)[::-1]):
        if not fit_pairs or not eval_pairs:
            continue
        th, info = _fit(tr, fit_pairs, med, ~seen, first=first(fit_pairs))
        fold_theta.append(th)
        iters += info["iterations"]
        ev = res_of(th, eval_pairs)
        # every frame with a correction, its part removed (the others kept), on the pairs touching it: one batch
        loo_frames = [i for i in range(n) if np.any(th[i]) and any(i in p for p in eval_pairs)]
        if not loo_frames:
            continue
        grp = [(i, p) for i in loo_frames for p in eval_pairs if i in p]
        who = np.array([i for i, _ in grp])
        lp = [p for _, p in grp]
        src, tgt = np.array([p[0] for p in lp]), np.array([p[1] for p in lp])
        loo = tr.transfer(lp, th, k, use_shift, med, raw_i=src == who, raw_j=tgt == who)
        a_loo = np.abs(loo.r)
        for i in loo_frames:
            fit_r[i].append(ev.touching(i))
            x = a_loo[who[loo.q] == i]
            loo_r[i].append(x[x < OCCLUSION_LOG])
    gain = np.array([(_median(loo_r[i]) / _median(fit_r[i]) - 1.0) if fit_r[i] and _median(fit_r[i]) > 0 else 0.0
                     for i in range(n)])
    gain = np.nan_to_num(gain, nan=0.0)
    keep = seen & (gain >= min_gain)
    if keep.any():
        # plausibility of the joint fit (all pairs) of the frames that passed (the pre-check's fit where they all did)
        if pre is not None and np.array_equal(keep, seen):
            theta, info = pre[0].copy(), pre[1]
        else:
            theta, info = _fit(tr, pairs, med, ~keep, first=first(pairs))
            pre = None
        iters += info["iterations"]
        plausible = np.max(np.abs(theta), axis=1) <= MAX_COEFF
        if not plausible[keep].all():
            keep &= plausible
            pre = None
            if keep.any():
                theta, info = _fit(tr, pairs, med, ~keep, first=first(pairs))
                iters += info["iterations"]
    diag: dict = {"iterations": iters, "stride": stride, "pairs": len(pairs), "precheck": precheck,
                  "fold_coeffs": [t[:, 1:].tolist() for t in fold_theta],
                  "frame_residual_before": [None if not np.isfinite(x) else float(x) for x in pf0]}
    ident.per_frame_gain = gain
    ident.diagnostics = diag
    if not keep.any():
        return done(ident, "no frame's correction carries over to held-out pairs")
    diag["iterations"] = iters
    diag["sigma"] = info["sigma"]
    theta[~keep] = 0.0
    final = _unpack(theta, mode, n, k, use_shift, med, keep)
    # theta of the frames the fit left free is unchanged, the others were locked at 0: the pre-check's costs hold
    cost1, pf1 = (pre[2], pre[3]) if pre is not None else _held_cost(res_of(theta, pairs), n)
    diag["frame_residual_after"] = [None if not np.isfinite(x) else float(x) for x in pf1]
    final.per_frame_gain = gain
    final.residual_before, final.residual_after = cost0, cost1
    final.diagnostics = diag
    if not (cost1 <= MAX_ADEQUATE_RATIO * cost0):
        ident.residual_after = cost0
        diag["rejected_residual_after"] = cost1
        return done(ident, f"held-out residual {cost0:.4f} -> {cost1:.4f}: the model explains too little of it")
    # the alternative: one field shared by all frames (and per-frame scales)
    th_sh, info = _fit(tr, pairs, med, ~seen, shared=True, first=first(pairs))
    diag["iterations"] += info["iterations"]
    cost_sh, _ = _held_cost(tr.residuals(th_sh, pairs, len(basis_names(SHARED_MODE)), False, med), n)
    diag["shared_residual"] = cost_sh
    diag["shared_coeffs"] = th_sh[0, 1:].tolist()
    if cost_sh <= (1.0 + SHARED_MARGIN) * cost1:
        ident.residual_after = cost0
        diag["rejected_residual_after"] = cost1
        return done(ident, f"held-out residual {cost0:.4f} -> {cost1:.4f}, a field common to all frames "
                           f"{cost_sh:.4f}: not a per-frame error")
    return done(final, "ok")


# ---------------------------------------------------------------------------------------------------------------
# The common mode from the sparse feature matches, triangulated with the known poses (mode ``tilt_metric``)
# ---------------------------------------------------------------------------------------------------------------

METRIC_SUFFIX = "_metric"
"""A mode ending in this (``tilt_metric``) also fits the field common to the submap's frames from the sparse
matches (``fit_common_mode``)."""
COMMON_PIXEL_SIGMA_MIN = 0.3
"""Floor (pixels) of a feature match's localization noise, which is estimated from the matches' distances to
their epipolar planes."""
COMMON_DEPTH_SIGMA = 0.005
"""Floor (log units) of a match end's own depth noise, added to its triangulation uncertainty."""
COMMON_MAX_SIGMA = 0.2
"""A match end whose triangulated depth is more uncertain than this (log units: a short baseline) is not used."""
COMMON_EDGE_RADIUS = 3
"""A match end is used only where the depth is smooth (within 5 %, all valid) over the square of this radius
(pixels) around it: a keypoint's support straddling a depth edge (a silhouette corner) is not one surface point,
and its triangulation is biased."""
COMMON_EFFECTIVE = 300.0
"""The match ends of a submap count as at most this many independent samples (their depth errors are spatially
correlated), for the posterior uncertainty of the common field."""
COMMON_PRIOR_SIGMA = {"c": 0.05, "lin": 0.03, "quad": 0.02, "shift": 0.1}
"""Priors of the common field toward no correction (log units at the image border)."""
COMMON_MAX_STD = 0.004
"""The common field is corrected only where the matches fix each of its coefficients to within this posterior
standard deviation (log units): with short baselines the triangulation says too little (a rotating camera)."""
COMMON_MIN_GAIN = 0.02
"""The common field, fitted on one fold of the match pairs, must lower the other fold's robust cost by at least
this fraction (both folds pooled)."""
COMMON_QUAD_MARGIN = 0.10
"""The common tilt is rejected when a common quadratic field lowers the held-out robust cost by more than this
fraction below it: the common error is of another form (a lens-like radial warp), and a tilt fitted to the
matches' part of the image would be its projection there, not the frames' error."""
COMMON_FRAMES_MARGIN = 0.25
"""A scale-only common correction is rejected when one log-scale per frame, fitted on one fold, lowers the other
fold's robust cost by more than this fraction below it: the triangulation then disagrees with frame opt's relative
scales (measured: 44 % under a per-frame depth shift, where C was 1.6 % off at a posterior std of 0.12 %; 10-12 %
where frame opt left a 0.5-1 % slope across the frames and C was still right)."""
COMMON_MIN_ENDS = 40
"""Fewer usable match ends than this (per fold: half of it): no common correction."""
COMMON_HUBER_K = 2.0
"""Huber threshold of the common fit, in units of each end's sigma."""
COMMON_REJECT = 5.0
"""Ends beyond this many sigmas (after the robust rescaling) are rejected as outliers."""
COMMON_ITERATIONS = 6
"""IRLS iterations of the common fit."""


@dataclass
class SparseEnds:
    """Both ends of every usable sparse match as absolute depth observations (frame i's depth at u_i against the
    depth of the point triangulated from (u_i, u_j) with the poses): frame ``(E,)``, basis ``(E, 5)`` (quadratic
    basis at the pixel, ``basis``), r ``(E,)`` log(d(u) / z_triangulated) at the current depth, sigma ``(E,)`` its
    uncertainty (triangulation geometry and ``COMMON_DEPTH_SIGMA``, log units), pair ``(E,)`` index into
    ``pairs``, the unordered frame pairs (for the folds); pixel_sigma: the matches' localization noise (px); depth
    ``(E,)`` the frame's depth d(u) at the end, metres (the inverse-depth shift's Jacobian)."""

    frame: np.ndarray
    basis: np.ndarray
    r: np.ndarray
    sigma: np.ndarray
    pair: np.ndarray
    pairs: list[tuple[int, int]]
    pixel_sigma: float
    depth: np.ndarray

    def take(self, m: np.ndarray) -> SparseEnds:
        """The ends selected by ``m`` (bool or index array)."""
        return SparseEnds(self.frame[m], self.basis[m], self.r[m], self.sigma[m], self.pair[m], self.pairs,
                          self.pixel_sigma, self.depth[m])

    def __len__(self) -> int:
        return len(self.r)


def _lookup_smooth(depth: np.ndarray, valid: np.ndarray, frame: np.ndarray, uv: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear depth of ``depth`` ``(N, h, w)`` at pixels ``uv`` ``(M, 2)`` of frames ``frame`` ``(M,)`` where the
    4 neighbours are valid and within 5 % of each other (no depth edge) -> (depth (M,) metres, ok (M,))."""
    _, h, w = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    u0 = np.clip(np.floor(np.where(ok, u, 0)).astype(np.int64), 0, w - 2)
    v0 = np.clip(np.floor(np.where(ok, v, 0)).astype(np.int64), 0, h - 2)
    fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
    base = frame * (h * w) + v0 * w + u0
    D, V = depth.reshape(-1), valid.reshape(-1)
    idx = np.stack([base, base + 1, base + w, base + w + 1])
    q = D[idx].astype(np.float64)
    ok &= np.all(V[idx], axis=0) & np.all(q > 0, axis=0)
    ok &= q.max(0) <= 1.05 * np.maximum(q.min(0), 1e-12)
    d = (q[0] * (1 - fu) + q[1] * fu) * (1 - fv) + (q[2] * (1 - fu) + q[3] * fu) * fv
    return np.where(ok, d, 0.0), ok


def _smooth_at(depth: np.ndarray, valid: np.ndarray, frame: np.ndarray, uv: np.ndarray, radius: int) -> np.ndarray:
    """``(M,)`` bool at pixels ``uv`` ``(M, 2)`` (rounded) of frames ``frame`` ``(M,)`` of depth ``(N, h, w)``: every
    pixel of the ``(2 radius + 1)`` square around (clipped to the image) is valid and within 5 % of the others.
    Gathered at the M pixels only (a whole-image min / max filter cost 12 ms per 504 px submap)."""
    _, h, w = depth.shape
    d = np.where(valid, depth, 0.0).astype(np.float32).reshape(-1)
    off = np.arange(-radius, radius + 1)
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64)[:, None] + off[None, :], 0, w - 1)  # (M, k)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64)[:, None] + off[None, :], 0, h - 1)
    idx = frame.astype(np.int64)[:, None, None] * (h * w) + v[:, :, None] * w + u[:, None, :]  # (M, k, k)
    win = d[idx].reshape(len(uv), -1)
    mn, mx = win.min(axis=1), win.max(axis=1)
    return (mn > 0) & (mx <= 1.05 * mn)


def sparse_ends(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                matches: Sequence[PairMatches]) -> SparseEnds:
    """Triangulate every sparse match with the poses and compare with the depth at both ends.

    depth ``(N, h, w)`` metres, valid ``(N, h, w)``, K ``(N, 3, 3)``, T_world_cam ``(N, 4, 4)`` camera-to-world;
    matches: feature matches (kind "sparse"; dense ones carry no independent geometry and are skipped). Midpoint
    triangulation of the two rays; per end the log-depth uncertainty ``sigma_ang * sqrt((rho_o / rho)^2 +
    cos^2 theta) / sin theta`` (rho the ranges, theta the parallax; ``sigma_ang`` the matches' angular noise,
    estimated robustly from their distances to the epipolar planes, floor ``COMMON_PIXEL_SIGMA_MIN`` px), plus
    ``COMMON_DEPTH_SIGMA``. Ends behind a camera, at a depth edge or beyond ``COMMON_MAX_SIGMA`` are dropped."""
    sp = [p for p in matches if p.kind == "sparse" and len(p.uv_i)]
    _, h, w = depth.shape
    empty = SparseEnds(np.zeros(0, np.int64), np.zeros((0, 5)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64),
                       [], COMMON_PIXEL_SIGMA_MIN, np.zeros(0))
    if not sp:
        return empty
    und = sorted({(min(p.i, p.j), max(p.i, p.j)) for p in sp})
    pid = {q: k for k, q in enumerate(und)}
    sizes = np.array([len(p.uv_i) for p in sp])
    fi = np.repeat([int(p.i) for p in sp], sizes)
    fj = np.repeat([int(p.j) for p in sp], sizes)
    pair = np.repeat([pid[(min(p.i, p.j), max(p.i, p.j))] for p in sp], sizes)
    uvi = np.concatenate([np.asarray(p.uv_i, np.float64) for p in sp])
    uvj = np.concatenate([np.asarray(p.uv_j, np.float64) for p in sp])

    def ray(f: np.ndarray, uv: np.ndarray) -> np.ndarray:  # world direction with camera-z component 1, (M, 3)
        Kf = K[f]
        c = np.stack([(uv[:, 0] - Kf[:, 0, 2]) / Kf[:, 0, 0], (uv[:, 1] - Kf[:, 1, 2]) / Kf[:, 1, 1],
                      np.ones(len(f))], axis=1)
        return np.einsum("mab,mb->ma", T[f, :3, :3], c)

    T = np.asarray(T_world_cam, np.float64)
    ri, rj = ray(fi, uvi), ray(fj, uvj)
    w0 = T[fi, :3, 3] - T[fj, :3, 3]
    a, b, c = (ri * ri).sum(1), (ri * rj).sum(1), (rj * rj).sum(1)
    d, e = (ri * w0).sum(1), (rj * w0).sum(1)
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_i = (b * e - c * d) / det  # z-depth in camera i (its ray has camera-z 1)
        lam_j = (a * e - b * d) / det
        cos_t = np.clip(b / np.sqrt(a * c), -1.0, 1.0)
        sin_t = np.sqrt(1.0 - cos_t ** 2)
        # angle of ray j out of the epipolar plane of ray i: the matches' localization noise (both rays)
        nrm = np.cross(-w0, ri)
        out = np.abs((rj * nrm).sum(1)) / (np.linalg.norm(nrm, axis=1) * np.sqrt(c))
    base_ok = (np.linalg.norm(w0, axis=1) > 1e-6) & np.isfinite(out)
    f_mean = float(np.mean(K[:, 0, 0] + K[:, 1, 1]) / 2.0)
    sig_px = COMMON_PIXEL_SIGMA_MIN
    if base_ok.sum() >= 10:
        sig_px = max(COMMON_PIXEL_SIGMA_MIN, 1.4826 * float(np.median(out[base_ok])) * f_mean / np.sqrt(2.0))
    s_ang = sig_px / f_mean
    rho_i, rho_j = lam_i * np.sqrt(a), lam_j * np.sqrt(c)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_i = s_ang * np.sqrt((rho_j / rho_i) ** 2 + cos_t ** 2) / sin_t
        s_j = s_ang * np.sqrt((rho_i / rho_j) ** 2 + cos_t ** 2) / sin_t
    di, oki = _lookup_smooth(depth, valid, fi, uvi)
    dj, okj = _lookup_smooth(depth, valid, fj, uvj)
    if COMMON_EDGE_RADIUS > 0:
        smooth = _smooth_at(depth, valid, np.concatenate([fi, fj]),
                            np.nan_to_num(np.concatenate([uvi, uvj]), nan=-1.0), COMMON_EDGE_RADIUS)
        oki &= smooth[:len(fi)]
        okj &= smooth[len(fi):]
    geo = base_ok & (lam_i > MIN_Z) & (lam_j > MIN_Z) & (sin_t > 1e-6)
    frames = np.concatenate([fi, fj])
    uv = np.concatenate([uvi, uvj])
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.concatenate([np.log(di / lam_i), np.log(dj / lam_j)])
    sig = np.sqrt(np.concatenate([s_i, s_j]) ** 2 + COMMON_DEPTH_SIGMA ** 2)
    ok = np.concatenate([geo & oki, geo & okj]) & np.isfinite(r) & np.isfinite(sig) & (sig <= COMMON_MAX_SIGMA)
    if not ok.any():
        return empty
    return SparseEnds(frames[ok], basis(uv[ok], h, w, "quadratic"), r[ok], sig[ok],
                      np.concatenate([pair, pair])[ok], und, sig_px, np.concatenate([di, dj])[ok])


@dataclass
class CommonFit:
    """A field common to all frames fitted to sparse ends: theta ``(1 + K,)`` (log-scale, then the basis
    coefficients), std ``(1 + K,)`` posterior standard deviations (the effective count capped), scale the robust
    rescaling of the ends' sigmas, used ``(E,)`` bool the inliers; d_ref (metres) where the last parameter is an
    inverse-depth shift in units of 1 / d_ref (``_common_model``), else None."""

    theta: np.ndarray
    std: np.ndarray
    scale: float
    used: np.ndarray
    d_ref: float | None = None


def _common_design(ends: SparseEnds, k: int) -> np.ndarray:
    return np.concatenate([np.ones((len(ends), 1)), ends.basis[:, :k]], axis=1)


def _frame_design(ends: SparseEnds, n: int) -> np.ndarray:
    """One log-scale per frame: the one-hot ``(E, n)`` of the ends' frames."""
    return (ends.frame[:, None] == np.arange(n)[None, :]).astype(np.float64)


def _common_model(ends: SparseEnds, theta: np.ndarray, X: np.ndarray, d_ref: float | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Residual ``(E,)`` log(d'(u) / z) of the ends under the common correction ``theta`` and its Jacobian ``(E, P)``:
    linear in the columns of ``X``; with ``d_ref`` (metres) the last parameter is an inverse-depth shift in units of
    1 / d_ref, ``d' = d exp(X theta) / (1 + theta[-1] d / d_ref)`` (``DepthCorrection.inv_shift``)."""
    if d_ref is None:
        return ends.r + X @ theta, X
    q = ends.depth / d_ref
    den = np.maximum(1.0 + theta[-1] * q, INV_SHIFT_MIN_DENOM)
    return ends.r + X @ theta[:-1] - np.log(den), np.concatenate([X, (-q / den)[:, None]], axis=1)


def _fit_common(ends: SparseEnds, k: int, X: np.ndarray | None = None, *, shift: bool = False) -> CommonFit:
    """Robust Gauss-Newton of ``r + theta . (1, B_1..B_k) ~ 0`` over the ends (Huber ``COMMON_HUBER_K`` in units of
    each end's sigma times a robust rescaling of all of them, rejection beyond ``COMMON_REJECT``), priors
    ``COMMON_PRIOR_SIGMA``; ``X`` ``(E, P)`` another design (each column a log-scale, prior ``c``); ``shift``: one more
    parameter, last, an inverse-depth shift in units of 1 / ``d_ref`` (the ends' median depth, ``CommonFit.d_ref``;
    ``_common_model``), prior ``shift``."""
    start = -float(np.median(ends.r))
    if X is None:
        X = _common_design(ends, k)
        prior = np.array([COMMON_PRIOR_SIGMA["c"]] + [COMMON_PRIOR_SIGMA["lin"]] * min(k, 2)
                         + [COMMON_PRIOR_SIGMA["quad"]] * max(k - 2, 0)) ** -2.0
        theta = np.zeros(k + 1)
        theta[0] = start
    else:
        prior = np.full(X.shape[1], COMMON_PRIOR_SIGMA["c"] ** -2.0)
        theta = np.full(X.shape[1], start)
    d_ref = float(np.median(ends.depth)) if shift and len(ends) else None
    if d_ref is not None:
        prior = np.append(prior, COMMON_PRIOR_SIGMA["shift"] ** -2.0)
        theta = np.append(theta, 0.0)
    P = np.diag(prior)
    scale = 1.0
    used = np.ones(len(ends), bool)
    cap = min(1.0, COMMON_EFFECTIVE / max(len(ends), 1))
    J = X
    for _ in range(COMMON_ITERATIONS + (COMMON_SHIFT_EXTRA_ITERATIONS if d_ref is not None else 0)):
        f, J = _common_model(ends, theta, X, d_ref)
        z = f / ends.sigma
        scale = max(1.0, 1.4826 * float(np.median(np.abs(z))))
        a = np.abs(z) / scale
        used = a < COMMON_REJECT
        wgt = np.where(a <= COMMON_HUBER_K, 1.0, COMMON_HUBER_K / np.maximum(a, 1e-12))
        wgt = np.where(used, wgt, 0.0) / (ends.sigma * scale) ** 2
        step = np.linalg.solve((J * wgt[:, None]).T @ J + P, -((J * wgt[:, None]).T @ f + P @ theta))
        theta = theta + step
        if np.max(np.abs(step)) < 1e-5:
            break
    if d_ref is not None:
        J = _common_model(ends, theta, X, d_ref)[1]
    Hc = (J * (np.where(used, 1.0, 0.0) / (ends.sigma * scale) ** 2 * cap)[:, None]).T @ J + P
    std = np.sqrt(np.diag(np.linalg.inv(Hc)))
    return CommonFit(theta, std, scale, used, d_ref)


def _jackknife_std(ends: SparseEnds, *, shift: bool = False) -> np.ndarray:
    """Leave-one-frame-out jackknife standard deviations of the scale-only common fit's parameters ``(1,)`` (C), or
    with ``shift`` ``(2,)`` (C, the inverse-depth shift in units of the full fit's 1 / d_ref): what the data say about
    their uncertainty where the ends' errors are correlated within a frame (a smooth depth distortion, a
    misregistered frame), which the posterior std, counting ends as independent, does not see. 0 with < 3 frames."""
    frames = np.unique(ends.frame)
    if len(frames) < 3:
        return np.zeros(1 + int(shift))
    if shift:
        d_ref = float(np.median(ends.depth))
        est = np.array([_fit_shift_at(ends.take(ends.frame != f), d_ref) for f in frames])
    else:
        est = np.array([_fit_common(ends.take(ends.frame != f), 0).theta for f in frames])
    n = len(est)
    return np.sqrt((n - 1) / n * np.sum((est - est.mean(axis=0)) ** 2, axis=0))


def _fit_shift_at(ends: SparseEnds, d_ref: float) -> np.ndarray:
    """(C, shift) of ``_fit_common(ends, 0, shift=True)`` with the shift expressed in units of 1 / ``d_ref``."""
    fit = _fit_common(ends, 0, shift=True)
    assert fit.d_ref is not None
    return np.array([fit.theta[0], fit.theta[1] * d_ref / fit.d_ref])


def _scale_z(full: CommonFit, moved: float, jack: float | None) -> float:
    """How many uncertainties the source's scale the baselines see (C + ``moved``), or C itself where it is larger
    (frame opt moved the frames' common scale the wrong way), is off 0: the larger of C's posterior std and the
    jackknife ``jack`` (None: not computed), ``COMMON_SCALE_SYSTEMATIC`` in quadrature."""
    spread = float(full.std[0]) if jack is None else max(float(full.std[0]), jack)
    c = float(full.theta[0])
    # C's own significance, held to a higher bar: the source's own scale, C + moved, already says "not significant"
    own = abs(c) * COMMON_SCALE_MIN_Z / COMMON_SCALE_OWN_MIN_Z if COMMON_SCALE_OWN_Z else 0.0
    return max(abs(c + moved), own) / float(np.hypot(spread, COMMON_SCALE_SYSTEMATIC))


def _scale_verdict(full: CommonFit, max_std: float, moved: float, jack: float | None) -> str | None:
    """Why a scale-only common fit ``full`` is refused by its uncertainty gates (posterior std beyond ``max_std``,
    significance below ``COMMON_SCALE_MIN_Z``: ``_scale_z``), or None where it passes them."""
    if np.max(full.std) > max_std:
        return f"posterior std {np.max(full.std):.4f} > {max_std}: the baselines say too little"
    if _scale_z(full, moved, jack) >= COMMON_SCALE_MIN_Z:
        return None
    c = float(full.theta[0])
    jk = "" if jack is None else f", jackknife over frames {jack:.4f}"
    return (f"the source's scale {c + moved:+.4f} (frame opt {moved:+.4f}, C {c:+.4f}) within {COMMON_SCALE_MIN_Z} x "
            f"(std {float(full.std[0]):.4f}{jk}, with the {COMMON_SCALE_SYSTEMATIC} systematic floor) of 0")


def _shift_verdict(fit: CommonFit, jack: np.ndarray | None, depth_max: float) -> str | None:
    """Why the inverse-depth shift of a scale-and-shift common fit is refused by its uncertainty and range gates
    (posterior std beyond ``COMMON_SHIFT_MAX_STD``; below ``COMMON_SHIFT_MIN_Z`` uncertainties off 0, the larger of
    the posterior std and the jackknife ``jack`` (None: not computed) with ``COMMON_SHIFT_SYSTEMATIC`` in
    quadrature; a correction at the deepest end, ``depth_max`` metres, beyond ``1 / COMMON_SHIFT_MIN_DENOM``), or None
    where it passes."""
    assert fit.d_ref is not None
    beta, std = float(fit.theta[-1]), float(fit.std[-1])
    if 1.0 + beta * depth_max / fit.d_ref < COMMON_SHIFT_MIN_DENOM:
        return f"shift {beta:+.4f} (at {fit.d_ref:.2f} m) would more than stretch the depth at {depth_max:.2f} m by " \
               f"1 / {COMMON_SHIFT_MIN_DENOM}"
    if std > COMMON_SHIFT_MAX_STD:
        return f"shift std {std:.4f} > {COMMON_SHIFT_MAX_STD}: the depths seen say too little"
    spread = std if jack is None else max(std, float(jack[-1]))
    z = abs(beta) / float(np.hypot(spread, COMMON_SHIFT_SYSTEMATIC))
    if z < COMMON_SHIFT_MIN_Z:
        jk = "" if jack is None else f", jackknife {float(jack[-1]):.4f}"
        return f"shift {beta:+.4f} (at {fit.d_ref:.2f} m) within {COMMON_SHIFT_MIN_Z} x (std {std:.4f}{jk}) of 0"
    return None


def _common_cost(ends: SparseEnds, theta: np.ndarray, scale: float, X: np.ndarray | None = None,
                 d_ref: float | None = None) -> float:
    """Mean Huber cost of the ends at the common field ``theta`` (sigmas rescaled by ``scale``; rejected ends
    count as the rejection bound); ``X`` another design, ``d_ref`` an inverse-depth shift last (as ``_fit_common``)."""
    X = _common_design(ends, len(theta) - 1 - int(d_ref is not None)) if X is None else X
    a = np.abs(_common_model(ends, theta, X, d_ref)[0]) / (ends.sigma * scale)
    a = np.minimum(a, COMMON_REJECT)
    rho = np.where(a <= COMMON_HUBER_K, 0.5 * a * a, COMMON_HUBER_K * (a - 0.5 * COMMON_HUBER_K))
    return float(np.mean(rho))


def fit_common_mode(ends: SparseEnds, mode: str = "tilt", *, scale_only: bool = False, relaxed: bool = False,
                    moved: float = 0.0) -> tuple[np.ndarray | None, dict]:
    """The field common to a submap's frames (``exp(C + A x + B y)`` for ``tilt``) from the sparse ends, gated:
    enough ends; cross-validation over two folds of the match pairs (``pair_folds``): the field fitted on one fold
    must lower the other's robust cost by ``COMMON_MIN_GAIN``; each coefficient fixed to ``COMMON_MAX_STD``
    (posterior); none beyond ``MAX_COEFF``; a common quadratic field not better on the held-out folds by
    ``COMMON_QUAD_MARGIN``. -> (theta ``(1 + K,)`` log units to add to every frame's log-scale and coefficients,
    or None where a gate failed; the record with the reason).

    ``scale_only``: the common log-scale C alone (theta ``(1,)``), bounded by ``COMMON_MAX_SCALE``; rejected where a
    common tilt or quadratic field fitted on one fold explains the other better by ``COMMON_QUAD_MARGIN`` (the
    common error is not a scale, and C would be its projection onto the matched part of the image). ``relaxed``
    (with ``scale_only``; where frame opt found the submap's parallax sufficient): a C less certain than
    ``COMMON_MAX_STD`` is still applied where it is significant (``COMMON_SCALE_MAX_STD``, ``COMMON_SCALE_MIN_Z``).
    ``moved``: the mean log-scale frame opt already gave the frames (the depth's common scale, before C, is the depth
    source's times ``exp(moved)``): a scale-only C is applied where ``C + moved``, the baselines' verdict on the
    source's own scale, is significant. With ``COMMON_SHIFT``, a scale-only fit may come back as (C, beta), an
    inverse-depth shift ``b = beta / d_ref`` with it (``info["model"] == "scale_shift"``, ``info["d_ref"]`` metres;
    ``_common_model``), where the shift passes its gates (``_shift_verdict``, ``COMMON_SHIFT_MARGIN``)."""
    k = 0 if scale_only else len(basis_names(mode))
    info: dict = {"ends": len(ends), "pixel_sigma": ends.pixel_sigma, "scale_only": scale_only}
    if len(ends) < COMMON_MIN_ENDS:
        info["reason"] = f"{len(ends)} usable sparse match ends < {COMMON_MIN_ENDS}"
        return None, info
    full = _fit_common(ends, k)
    info.update(theta=full.theta.tolist(), std=full.std.tolist(), scale=full.scale,
                inliers=int(full.used.sum()), median_sigma=float(np.median(ends.sigma)))
    max_std = COMMON_SCALE_MAX_STD if scale_only and relaxed else COMMON_MAX_STD
    # a scale-only C less certain than max_std is applied shrunk by its uncertainty (``COMMON_SCALE_SHRINK``)
    std_cap = max(max_std, COMMON_SCALE_SHRINK_MAX_STD) if scale_only and COMMON_SCALE_SHRINK else max_std
    # scale only, the cheap gates first (every gate must pass, and the jackknife can only raise the uncertainty):
    # most submaps' C is small, and the folds and the jackknife cost most of the fit
    shifted = _fit_common(ends, 0, shift=True) if scale_only and COMMON_SHIFT else None
    if shifted is not None:
        info.update(shift_theta=shifted.theta.tolist(), shift_std=shifted.std.tolist(), d_ref=shifted.d_ref)
        shift_why = _shift_verdict(shifted, None, float(np.max(ends.depth)))
        if shift_why:
            shifted = None
            info["shift_reason"] = shift_why
    if scale_only and shifted is None and (why := _scale_verdict(full, std_cap, moved, None)):
        info.update(moved=moved, reason=why)
        return None, info
    n = 1 + max(max(p) for p in ends.pairs)
    _, second = pair_folds(ends.pairs, n)
    fold = np.array([int(p in set(second)) for p in ends.pairs], np.int64)
    costs = {"none": 0.0, "tilt": 0.0, "quadratic": 0.0}
    if scale_only:
        costs.update(plane=0.0, frames=0.0, shift=0.0)
    folds_used = 0
    for f in (0, 1):
        tr, te = ends.take(fold[ends.pair] != f), ends.take(fold[ends.pair] == f)
        if len(tr) < COMMON_MIN_ENDS // 2 or len(te) < COMMON_MIN_ENDS // 2:
            continue
        folds_used += 1
        ft, fq = _fit_common(tr, k), _fit_common(tr, 5)
        costs["none"] += _common_cost(te, np.zeros(k + 1), full.scale)
        costs["tilt"] += _common_cost(te, ft.theta, full.scale)
        costs["quadratic"] += _common_cost(te, fq.theta, full.scale)
        if scale_only:
            costs["plane"] += _common_cost(te, _fit_common(tr, 2).theta, full.scale)
            fr = _fit_common(tr, 0, _frame_design(tr, n))
            costs["frames"] += _common_cost(te, fr.theta, full.scale, _frame_design(te, n))
            if shifted is not None:
                fs = _fit_common(tr, 0, shift=True)
                costs["shift"] += _common_cost(te, fs.theta, full.scale, d_ref=fs.d_ref)
    info["heldout_cost"] = costs
    if folds_used == 0:
        info["reason"] = "too few match pairs for held-out folds"
        return None, info
    if shifted is not None:  # the range term must predict held-out pairs clearly better than a scale alone
        if costs["shift"] >= (1.0 - COMMON_SHIFT_MARGIN) * costs["tilt"]:
            info["shift_reason"] = (f"held-out cost with the shift {costs['shift']:.3f} not below "
                                    f"{1.0 - COMMON_SHIFT_MARGIN} x the scale's {costs['tilt']:.3f}")
            shifted = None
        elif why := _shift_verdict(shifted, _jackknife_std(ends, shift=True), float(np.max(ends.depth))):
            info["shift_reason"] = why
            shifted = None
        else:  # from here on the gates judge the scale-and-shift model
            costs["scale"] = costs["tilt"]
            full, costs["tilt"] = shifted, costs["shift"]
            info.update(model="scale_shift", shift_reason="ok")
    gain = 1.0 - costs["tilt"] / costs["none"] if costs["none"] > 0 else 0.0
    info["gain"] = gain
    if gain < COMMON_MIN_GAIN:
        info["reason"] = f"held-out gain {gain:.3f} < {COMMON_MIN_GAIN}"
        return None, info
    if shifted is None and np.max(full.std) > std_cap:
        info["reason"] = f"posterior std {np.max(full.std):.4f} > {std_cap}: the baselines say too little"
        return None, info
    theta = full.theta.copy()
    if scale_only and shifted is None:
        jack = float(_jackknife_std(ends)[0])
        info.update(z=_scale_z(full, moved, jack), moved=moved, jackknife_std=jack)
        if why := _scale_verdict(full, std_cap, moved, jack):
            info["reason"] = why
            return None, info
        if float(full.std[0]) > max_std:  # less certain than trusted: C shrunk toward 0 by its uncertainty
            spread = float(np.hypot(max(float(full.std[0]), jack), COMMON_SCALE_SYSTEMATIC))
            c = float(full.theta[0])
            theta[0] = np.sign(c) * max(0.0, abs(c) - COMMON_SCALE_MIN_Z * spread)
            info["shrunk_from"] = c
            if theta[0] == 0.0:
                info["reason"] = (f"C {c:+.4f} at posterior std {float(full.std[0]):.4f} > {max_std}: within "
                                  f"{COMMON_SCALE_MIN_Z} x {spread:.4f} of 0 once shrunk")
                return None, info
    if np.max(np.abs(full.theta)) > (COMMON_MAX_SCALE if scale_only else MAX_COEFF):
        info["reason"] = f"common field {np.round(full.theta, 3).tolist()} beyond " \
                         f"{COMMON_MAX_SCALE if scale_only else MAX_COEFF}"
        return None, info
    if scale_only and costs["plane"] < (1.0 - COMMON_QUAD_MARGIN) * costs["tilt"]:
        info["reason"] = (f"a common tilt explains the matches better than a scale (held-out cost "
                          f"{costs['plane']:.3f} vs {costs['tilt']:.3f}): not a common scale")
        return None, info
    if scale_only and costs["frames"] < (1.0 - COMMON_FRAMES_MARGIN) * costs["tilt"]:
        info["reason"] = (f"one scale per frame explains the matches better than a common one (held-out cost "
                          f"{costs['frames']:.3f} vs {costs['tilt']:.3f}): the triangulation disagrees with "
                          "frame opt's relative scales")
        return None, info
    if costs["quadratic"] < (1.0 - COMMON_QUAD_MARGIN) * costs["tilt"]:
        info["reason"] = (f"a common quadratic field explains the matches better (held-out cost "
                          f"{costs['quadratic']:.3f} vs {costs['tilt']:.3f}): not a common tilt")
        return None, info
    info["reason"] = "ok"
    return theta, info


COMMON_SHIFT = True
"""Where a scale-only common correction is fitted, a common inverse-depth shift is fitted with it (``1 / d' = e^-C
(1 / d + b)``: the affine error of a depth source in disparity, a depth-dependent bias the frames share) and kept
where its held-out pairs, its significance and its range say so (``COMMON_SHIFT_*``); else the scale alone."""
COMMON_SHIFT_MARGIN = 0.25
"""The scale-and-shift model must lower the held-out folds' robust cost by this share against the scale alone."""
COMMON_SHIFT_MIN_Z = 3.0
"""... and its shift (in units of 1 / the ends' median depth: the correction's change from there to twice as deep) be
at least this many uncertainties off 0 (the larger of posterior std and leave-one-frame-out jackknife)."""
COMMON_SHIFT_SYSTEMATIC = 0.005
"""Floor of that uncertainty (unitless, in quadrature), as ``COMMON_SCALE_SYSTEMATIC``."""
COMMON_SHIFT_MAX_STD = 0.02
"""A shift whose posterior std is beyond this (the ends span too narrow a range of depths) is not fitted."""
COMMON_SHIFT_MIN_DENOM = 0.7
"""At the deepest end ``1 + b d`` must stay above this (the correction there below 1 / 0.7)."""
COMMON_SHIFT_EXTRA_ITERATIONS = 4
"""Gauss-Newton iterations of a scale-and-shift fit beyond ``COMMON_ITERATIONS`` (the shift is not linear)."""
INV_SHIFT_MIN_DENOM = 0.5
"""``DepthCorrection.apply``: a pixel where ``1 + b d`` is not above this is dropped (an extrapolation of the fit
far beyond the depths it saw)."""
COMMON_MAX_SCALE = 0.3
"""Bound (log units) of a scale-only common correction (``fit_common_mode(scale_only=True)``): a depth source's
scale may be off by tens of percent for a whole batch (a metric GFM's per-scene bias)."""
COMMON_SCALE_SYSTEMATIC = 0.005
"""log-scale: what a scale from the baselines cannot be trusted better than, however many matches agree: a focal
length error of e scales every triangulated depth by 1 + e, and a calibrated camera's focal length is known to a
few tenths of a percent. (A SLAM scale error is not counted: a map consistent with the poses is what is asked.)
Errors correlated within a frame (a smooth depth distortion, misregistered colour and depth) are the jackknife's."""
COMMON_SCALE_MIN_Z = 3.0
"""A scale-only common correction is applied only where the source's scale the baselines see is at least this many
times its uncertainty away from 0: the larger of the posterior std and the leave-one-frame-out jackknife
(``_jackknife_std``), with ``COMMON_SCALE_SYSTEMATIC`` in quadrature (measured on 7-Scenes, colour registered at
f ~ 525 by hand: corrections of 2.5-3.3 % at posterior std 0.36 % had jackknife stds of 1.4-2.0 % and were wrong
by ~2 %; with the posterior std alone they cost 2.4 points at batch 6, 17.5 with a tight submap prior at batch 11)."""
COMMON_SCALE_SHRINK = True
"""A scale-only C whose posterior std is beyond the trusted bound (``COMMON_MAX_STD``, or ``COMMON_SCALE_MAX_STD``
where relaxed) but at most ``COMMON_SCALE_SHRINK_MAX_STD``, and significant as every C must be, is applied shrunk
toward 0 by ``COMMON_SCALE_MIN_Z`` uncertainties (the larger of posterior std and jackknife, with the floor): where
the estimate is within that many uncertainties of the truth the shrunk correction never overshoots, so it can only
lower the error, while a large shared error (tens of percent, seen with few-cm baselines) is mostly removed."""
COMMON_SCALE_SHRINK_MAX_STD = 0.03
"""Posterior std (log units) beyond which a scale-only C is not applied at all, shrunk or not."""
COMMON_SCALE_MAX_STD = 0.01
"""A scale-only C may be less certain than ``COMMON_MAX_STD`` (up to this posterior std) where frame opt did not pin
the submap's common scale for too little parallax (``fit_common_mode(relaxed=True)``; measured: on held-out
rotations with pinned submaps, corrections of 3-6 % at std 0.8-1 % overshot by 2-3 std, precision 76.2 -> 32.4 %)."""
COMMON_APPLY_TILT = True
"""Whether the common tilt (A, B) is applied, or only the common log-scale C (the tilt still fitted with it, so that
matches on one side of a tilted image do not bias C)."""
COMMON_AFTER_RELATIVE_ONLY = True
"""The common field is fitted only where the relative stage accepted a correction of the model's form in the
submap: where it abstained the error is not a tilt (a warp, a shift, none at all), and a common tilt fitted to
the matches would be the projection of another error onto the matched part of the image."""
COMMON_SCALE_OWN_Z = True
"""The significance of a scale-only C is the larger of the source's scale's (C + what frame opt moved) and C's own
held to ``COMMON_SCALE_OWN_MIN_Z``: where frame opt moved the frames' common scale away from what the baselines say,
C undoing it is significant even when the source's own scale was right."""
COMMON_SCALE_OWN_MIN_Z = 6.0
"""Uncertainties C itself must be off 0 where the source's scale C + moved is not significant (measured: at 3, a
held-out flat scene took C = +2 % at z 3.6 against a true -0.8 %; a 6.3 % correction undoing frame opt's +5.2 % was
at z 10)."""
COMMON_SCALE_WHERE_TILT_REFUSED = True
"""Where the relative stage accepted per-frame tilts but the common tilt (C, A, B) is refused by its gates, the
common log-scale C alone (and its shift) is fitted as where nothing relative was accepted (``scale_only``, the same
gates, shrinkage included); the record keeps the tilt's verdict (``diagnostics["common"]["tilt"]``)."""
COMMON_SCALE_WHERE_NO_RELATIVE = True
"""Where the relative stage accepted nothing, the common log-scale C alone is fitted from the sparse ends (same
gates, ``scale_only``): frame opt removes the scale differences between a batch's frames but holds their mean at
the depth source's (mean anchor), so a scale error the frames share stays unless the baselines correct it."""


def fit_depth_correction(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                         mode: str = "tilt", *, pairs: list[tuple[int, int]] | None = None,
                         min_gain: float = DEFAULT_MIN_GAIN,
                         matches: Sequence[PairMatches] | None = None,
                         parallax_ok: bool = False, moved: float = 0.0) -> DepthCorrection:
    """Fit and gate the per-frame correction of a submap's depth.

    depth ``(N, h, w)`` z-depth in metres (frame scales applied; 0 = invalid), valid ``(N, h, w)`` bool (the
    pixels fit to), K ``(N, 3, 3)``, T_world_cam ``(N, 4, 4)`` camera-to-world, ``mode`` one of ``MODES[1:]``,
    ``pairs`` ordered frame pairs for the transfers (default: every ordered pair), ``matches`` the submap's
    feature matches (pixels of ``depth``'s grid; used by ``*_metric`` modes). -> DepthCorrection (identity, with
    its reason, where nothing passed the gates).

    1. Relative (every mode): the per-frame fields from the dense transfers, their mean over the frames held at 0
       (``_fit_relative``; gates (1)-(4) of the module docstring).
    2. Absolute (``tilt_metric``): the field common to all frames (log-scale C and the tilt A, B, which the gauge
       of 1. leaves as frame opt had them) from the sparse matches triangulated with the poses, each end weighted
       by its triangulation uncertainty (``sparse_ends``, ``fit_common_mode``: cross-validated on held-out match
       pairs, posterior std, plausibility, no common field of another form); added to every frame with depth.
       Where it fails the record says why (``diagnostics["common"]["reason"]``) and 1. stands alone.
    """
    if mode == GRID_AFTER_TILT:
        return _tilt_then_grid(depth, valid, K, T_world_cam, pairs=pairs, min_gain=min_gain, matches=matches,
                               parallax_ok=parallax_ok, moved=moved)
    corr = _fit_relative(depth, valid, K, T_world_cam, mode, pairs=pairs, min_gain=min_gain)
    if not mode.endswith(METRIC_SUFFIX):
        return corr
    t0 = time.perf_counter()
    depth = np.asarray(depth, np.float32)
    valid = np.asarray(valid, bool) & (depth > 0)
    info: dict
    theta = None
    scale_only = COMMON_AFTER_RELATIVE_ONLY and not corr.applied
    if scale_only and not COMMON_SCALE_WHERE_NO_RELATIVE:
        info = {"reason": "the relative stage accepted nothing: no common tilt fitted"}
    else:
        ends = sparse_ends(corr.apply(depth) if corr.applied else depth, valid, np.asarray(K, np.float64),
                           np.asarray(T_world_cam, np.float64), matches or [])
        theta, info = fit_common_mode(ends, mode, scale_only=scale_only, relaxed=scale_only and parallax_ok,
                                      moved=moved)
        if theta is None and not scale_only and COMMON_SCALE_WHERE_TILT_REFUSED and len(ends) >= COMMON_MIN_ENDS:
            # the common tilt is not fixed by the matches: its scale alone may be (same gates as scale_only)
            theta, scale_info = fit_common_mode(ends, mode, scale_only=True, relaxed=parallax_ok, moved=moved)
            info = {**scale_info, "tilt": {k: info.get(k) for k in ("reason", "theta", "std")}}
    info["relative_accepted"] = corr.accepted.tolist()
    corr.diagnostics["common"] = info
    if theta is not None:
        on = valid.reshape(len(depth), -1).any(axis=1)
        if info.get("model") == "scale_shift":  # (C, the inverse-depth shift in units of 1 / d_ref)
            # fitted as d exp(C) / (1 + b d); applied after the scale: d1 / (1 + b exp(-C) d1) with d1 = d exp(C)
            corr.inv_shift[on] += float(theta[-1]) / float(info["d_ref"]) * np.exp(-float(theta[0]))
            theta = theta[:-1]
        corr.log_scale[on] += theta[0]
        if COMMON_APPLY_TILT and len(theta) > 1:
            corr.coeffs[on] += theta[1:]
        corr.accepted = corr.accepted | on
        corr.reason = "ok" if corr.reason == "ok" else f"{corr.reason}; the common field alone applied"
    corr.seconds += time.perf_counter() - t0
    return corr


_NO_DATA = ("too few frames or too little valid depth", "no overlapping pairs")
"""Reasons of ``_fit_relative`` that do not depend on the basis."""
GRID_AFTER_TILT = "tilt_metric_grid"
"""Mode: ``tilt_metric``; where it corrects nothing in the submap, the per-frame ``grid`` field
(``_tilt_then_grid``)."""


def _tilt_then_grid(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, *,
                    pairs: list[tuple[int, int]] | None, min_gain: float,
                    matches: Sequence[PairMatches] | None, parallax_ok: bool = False, moved: float = 0.0
                    ) -> DepthCorrection:
    """Mode ``tilt_metric_grid``: the ``tilt_metric`` correction where it applies; in a submap where it corrects no
    frame (its gates found no per-frame tilt: a smooth warp of higher order, an affine shift, or nothing at all),
    the relative per-frame ``grid`` field (``GRID_X`` x ``GRID_Y`` bilinear nodes, prior ``PRIOR_SIGMA["grid"]``
    per node, the mean over the frames of every node held at 0), fitted and gated by ``_fit_relative`` like the
    tilt (held-out pairs per frame, plausibility, adequacy on held-out pixels, no common field explaining it as
    well). The record keeps the tilt stage's reason (``diagnostics["tilt"]``)."""
    tilt = fit_depth_correction(depth, valid, K, T_world_cam, "tilt_metric", pairs=pairs, min_gain=min_gain,
                                matches=matches, parallax_ok=parallax_ok, moved=moved)
    if tilt.applied:
        tilt.diagnostics["grid"] = {"reason": "the tilt stage corrected the submap: no grid fitted"}
        return tilt
    if tilt.reason in _NO_DATA:  # the grid would find the same: nothing to fit to
        return tilt
    grid = _fit_relative(depth, valid, K, T_world_cam, "grid", pairs=pairs, min_gain=min_gain)
    grid.diagnostics["tilt"] = {"reason": tilt.reason, "common": tilt.diagnostics.get("common"),
                                "seconds": tilt.seconds}
    grid.seconds += tilt.seconds
    if not grid.applied:
        grid.reason = f"tilt: {tilt.reason}; grid: {grid.reason}"
    return grid
