"""Frame-level scale optimization inside a submap (method step 5), solved with GTSAM.

One log-scale ``a_i`` per frame (``s_i = exp(a_i)`` multiplies frame i's depth). Poses ``T_world_cam``
stay fixed. Each sparse match ``(u_i, u_j)`` between frames i and j gives a residual. The problem is
solved per connected component of the match graph with ONE compressed GTSAM factor per component
(``engine.robust_scale``): every residual, Jacobian and prior is evaluated in numpy and GTSAM gets an
equivalent ``nc + 1``-row square-root linearization, so there is no Python callback per match.
Robustness is per match: Huber weights psi(|r|)/|r| are recomputed from the current residuals at every
linearization (IRLS, as GTSAM's robust noise models do), then matches left beyond ``huber_k`` are
rejected and the problem is solved again on the inliers.

The residual (``RELATIVE``), with ``X_i = pi^-1(u_i, D_i(u_i); K_i)``, ``A = R_i X_i``, ``B = R_j X_j`` and
``dt = t_i - t_j``: the paper's world-frame vector ``s_i A - s_j B + dt`` divided by the mean scaled depth
of the match, ``r = (s_i A - s_j B + dt + delta_ij) / (0.5 (s_i d_i + s_j d_j))`` (unitless, fraction of
depth). With equal scales it is ``((1/s - 1) dt + delta / s) / d + n / d``: the noise term does not shrink
with ``s``, so collapse is not rewarded (the paper's metres do reward it). ``delta_ij`` is a per-pair
translation offset with prior ``translation_sigma`` (metres), eliminated in closed form: the relative
scales keep all their information, while the absolute scale is set by a pair's baseline only as far as the
baseline exceeds the translation uncertainty (elsewhere the priors decide).

Other residuals plug in as a ``ResidualModel`` (``FrameScaleOptions.residual``): the research formulations
(the paper's ``world3d``, ``logdepth``) live in ``scarf_service.bench.frame_scale_variants``, measured by
``bench.stages.compare_formulations`` and ``bench_7scenes_frame_scale``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import gtsam
import numpy as np

from scarf_service.engine.robust_scale import (
    LastValueMemo,
    compressed_factor,
    connected_components,
    huber,
    levenberg_marquardt,
)
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import validate_pose

if TYPE_CHECKING:
    from scarf_service.engine.config import MapConfig

DEFAULT_HUBER_K = 0.1
DEFAULT_PRIOR_SIGMA = 1.0  # log-scale; weak: a factor e away from 1 costs one sigma
DEFAULT_ANCHOR_SIGMA = 0.05  # log-scale; the authors' configuration
DEFAULT_MIN_MATCHES = 20  # valid matches for a pair to count as an edge
DEFAULT_MIN_FRAMES = 3  # frames of a component for it to be optimized
DEFAULT_MAX_ITERATIONS = 20  # Levenberg-Marquardt iterations per solve (Huber weights renewed at each)
OUTLIER_PASS_REL_TOL = 1e-4  # the first (Huber) solve only has to tell inliers from outliers
FINAL_PASS_REL_TOL = 1e-9  # relative cost decrease that ends a full solve
ABSOLUTE_COST_TOL = 1e-14  # cost decrease (whitened, unitless) that ends any solve
MAX_ABS_LOG_SCALE = 5.0  # residuals are evaluated with |a| clipped to this (s in [0.0067, 148])
DEFAULT_TRANSLATION_SIGMA = 0.02  # m: uncertainty of a pair's relative translation (SLAM, ~2 cm)
#: m: the translation offset of a pair of dense correspondences is as good as free: a transfer of frame i's depth
#: into j is where i's (wrongly scaled) point lands, so it says how the two depths compare (relative scale) but
#: nothing trustworthy about the absolute scale (measured: with the 2 cm of feature matches they moved whole
#: GFM-corrupted submaps by 2-9 %); the absolute scale stays with the feature matches and the anchor.
DENSE_TRANSLATION_SIGMA = 10.0
#: log-scale: how tightly ``FrameScaleOptions.pin_parallax`` / ``max_common`` hold a component's mean log-scale at 0.
PINNED_COMMON_SIGMA = 1e-3
RELATIVE_SIGMA = 0.02  # expected inlier size of the relative residual (fraction of depth): whitens it
BILINEAR_REL_TOL = 0.05  # neighbouring depths within 5 % of each other are interpolated, else nearest

#: Which frames tie the absolute scale to the depth: one frame's index, "mean" (the mean log-scale of each
#: component), or None (only the weak prior toward s = 1 and the baselines).
Anchor = int | Literal["mean"] | None


@dataclass
class PairMatches:
    """Matches between frames ``i`` and ``j`` of the submap: pixels ``(M, 2)`` float32 (x, y) in each,
    optional prior weights ``(M,)`` (non-negative, 1 = normal). kind: "sparse" (feature matches) or "dense"
    (depth transferred from i into j, ``engine.consistency``)."""

    i: int
    j: int
    uv_i: np.ndarray
    uv_j: np.ndarray
    weight: np.ndarray | None = None
    kind: str = "sparse"


@dataclass
class FrameScaleResult:
    """Solved per-frame scales.

    scales ``(N,)`` float64 multiply each frame's depth; optimized ``(N,)`` False where s stayed 1.
    reason: "ok" or why frames were left alone. iterations: Levenberg-Marquardt iterations summed over
    the solves. n_matches: matches with valid depth at both ends in optimized components;
    n_inliers: those with residual norm <= huber_k after the solve (translation offsets included).
    residual_before/after: at s = 1 and at the solution, median, mean, p90 of the per-match residual
    norm (the residual's units, see ``units``; without translation offsets) and ``world_m_median``, the
    median of the paper's world-frame 3-D distance in metres. components: frame indices per connected
    component of the match graph (every frame appears once). diagnostics: valid matches per input
    pair, components too small to solve, the sigma and translation_sigma used.
    """

    scales: np.ndarray
    optimized: np.ndarray
    reason: str
    iterations: int
    n_matches: int
    n_inliers: int
    residual_before: dict
    residual_after: dict
    components: list[list[int]]
    formulation: str = "relative"  # the residual model's name
    diagnostics: dict = field(default_factory=dict)



@dataclass
class MatchSet:
    """All usable matches of a submap, concatenated. fi, fj ``(M,)`` frame indices (I, J below);
    A, B ``(3, M)`` camera points rotated into the world frame (m); dt ``(3, M)`` = t_I - t_J (m, world);
    dI, dJ ``(M,)`` depths (m); zI, zJ ``(3, M)`` optical axes (world) of frames I and J (for residuals that
    transfer depth between the frames, ``bench.frame_scale_variants``);
    w ``(M,)`` prior weights; pair ``(M,)`` index into the input pairs. Vectors are stored
    component-major ``(3, M)``: numpy broadcasts per-match scalars over rows ~3x faster."""

    fi: np.ndarray
    fj: np.ndarray
    A: np.ndarray
    B: np.ndarray
    dt: np.ndarray
    dI: np.ndarray
    dJ: np.ndarray
    zI: np.ndarray
    zJ: np.ndarray
    w: np.ndarray
    pair: np.ndarray

    def take(self, m: np.ndarray) -> MatchSet:
        """The matches selected by ``m`` (bool or index array over M)."""
        return MatchSet(*(getattr(self, f)[..., m] for f in self.__dataclass_fields__))

    def __len__(self) -> int:
        return len(self.fi)



def _validate(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
              pairs: Sequence[PairMatches]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    depth = np.asarray(depth)
    if depth.ndim != 3:
        raise InvalidInputError(f"depth must have shape (N, h, w), got {depth.shape}")
    n = depth.shape[0]
    valid = np.asarray(valid)
    if valid.shape != depth.shape:
        raise InvalidInputError(f"valid shape {valid.shape} does not match depth shape {depth.shape}")
    K = np.asarray(K, np.float64)
    if K.shape != (n, 3, 3):
        raise InvalidInputError(f"K must have shape {(n, 3, 3)}, got {K.shape}")
    if not np.all(np.isfinite(K)) or np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
        raise InvalidInputError("K must be finite with positive focal lengths")
    T = np.asarray(T_world_cam, np.float64)
    if T.shape != (n, 4, 4):
        raise InvalidInputError(f"T_world_cam must have shape {(n, 4, 4)}, got {T.shape}")
    T = validate_pose(T)
    for k, p in enumerate(pairs):
        if not (0 <= int(p.i) < n and 0 <= int(p.j) < n) or int(p.i) == int(p.j):
            raise InvalidInputError(
                f"pairs[{k}] has frames ({p.i}, {p.j}); need two different frames in [0, {n})")
        ui, uj = np.asarray(p.uv_i), np.asarray(p.uv_j)
        if ui.ndim != 2 or ui.shape[1] != 2 or uj.shape != ui.shape:
            raise InvalidInputError(f"pairs[{k}] uv_i {ui.shape} and uv_j {uj.shape} must both be (M, 2)")
        if p.weight is not None:
            wt = np.asarray(p.weight)
            if wt.shape != (len(ui),):
                raise InvalidInputError(f"pairs[{k}] weight must have shape ({len(ui)},), got {wt.shape}")
            if not np.all(np.isfinite(wt)) or np.any(wt < 0):
                raise InvalidInputError(f"pairs[{k}] weight must be finite and non-negative")
    return depth, valid.astype(bool, copy=False), K, T


def _gather(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T: np.ndarray,
            pairs: Sequence[PairMatches]) -> MatchSet:
    """Concatenate the pairs' matches, look up depth at both ends, keep those valid at both."""
    h, w = depth.shape[1:]
    sizes = np.array([len(p.uv_i) for p in pairs], np.int64)
    if sizes.sum() == 0:
        z3 = np.zeros((3, 0))
        z1 = np.zeros(0)
        zi = np.zeros(0, np.int64)
        return MatchSet(zi, zi, z3, z3, z3, z1, z1, z3, z3, z1, zi)
    fi = np.repeat(np.array([int(p.i) for p in pairs], np.int64), sizes)
    fj = np.repeat(np.array([int(p.j) for p in pairs], np.int64), sizes)
    pair = np.repeat(np.arange(len(pairs)), sizes)
    uvI = np.concatenate([np.asarray(p.uv_i, np.float64) for p in pairs])
    uvJ = np.concatenate([np.asarray(p.uv_j, np.float64) for p in pairs])
    wts = np.concatenate([np.ones(len(p.uv_i)) if p.weight is None else np.asarray(p.weight, np.float64)
                          for p in pairs])

    flat_depth = depth.reshape(-1)
    flat_valid = valid.reshape(-1)

    def lookup(F: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear depth where the 4 neighbours are valid and agree within BILINEAR_REL_TOL, else
        nearest pixel (depth edges); -> (depth (M,), ok (M,)). Column-wise (no small-axis reductions)."""
        u, v = uv[:, 0], uv[:, 1]
        ok = np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
        u = np.where(ok, u, 0.0)
        v = np.where(ok, v, 0.0)
        base = F * (h * w)
        near = base + np.rint(v).astype(np.int64) * w + np.rint(u).astype(np.int64)
        d = flat_depth[near].astype(np.float64)
        with np.errstate(invalid="ignore"):
            ok &= flat_valid[near] & (d > 0) & (d < np.inf)
        u0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2)
        v0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2)
        fu = np.clip(u - u0, 0.0, 1.0)
        fv = np.clip(v - v0, 0.0, 1.0)
        i00 = base + v0 * w + u0
        corners = (i00, i00 + 1, i00 + w, i00 + w + 1)
        q00, q01, q10, q11 = (flat_depth[c].astype(np.float64) for c in corners)
        qok = flat_valid[corners[0]] & flat_valid[corners[1]] & flat_valid[corners[2]] & flat_valid[corners[3]]
        qmin = np.minimum(np.minimum(q00, q01), np.minimum(q10, q11))
        qmax = np.maximum(np.maximum(q00, q01), np.maximum(q10, q11))
        with np.errstate(invalid="ignore"):
            smooth = ok & qok & (qmin > 0) & (qmax <= (1 + BILINEAR_REL_TOL) * qmin)
        bil = (q00 * (1 - fu) + q01 * fu) * (1 - fv) + (q10 * (1 - fu) + q11 * fu) * fv
        d = np.where(smooth, bil, d)
        return np.where(ok, d, 0.0), ok

    dI, okI = lookup(fi, uvI)
    dJ, okJ = lookup(fj, uvJ)
    keep = okI & okJ & (wts > 0)

    def cam_points(frame: np.ndarray, uv: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Camera points of pixels ``uv`` with depths ``d``, rotated into the world frame ``(M, 3)``."""
        Kf = K[frame]
        x = (uv[:, 0] - Kf[:, 0, 2]) / Kf[:, 0, 0]
        y = (uv[:, 1] - Kf[:, 1, 2]) / Kf[:, 1, 1]
        X = np.stack([x * d, y * d, d], axis=1)
        out = np.empty_like(X)
        for f in np.unique(frame):  # a loop over the few frames, vectorized over matches
            sel = frame == f
            out[sel] = X[sel] @ T[f, :3, :3].T
        return out

    fi, fj, pair, uvI, uvJ, dI, dJ, wts = (a[keep] for a in (fi, fj, pair, uvI, uvJ, dI, dJ, wts))
    A = cam_points(fi, uvI, dI)
    B = cam_points(fj, uvJ, dJ)
    dt = T[fi, :3, 3] - T[fj, :3, 3]
    return MatchSet(fi, fj, A.T.copy(), B.T.copy(), dt.T.copy(), dI, dJ, T[fi, :3, 2].T.copy(),
                     T[fj, :3, 2].T.copy(), wts, pair)



#: (r, dr/da_I, dr/da_J), each ``(dim, M)``, of matches ``ms`` at log-scales ``a`` (N,); the derivatives
#: only when the flag asks for them (else None).
ResidualFn = Callable[[MatchSet, np.ndarray, bool], tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]


@dataclass(frozen=True)
class ResidualModel:
    """A per-match residual of frame-scale optimization: ``name``, ``units`` of its values, ``sigma`` its
    expected inlier size (those units; whitens the data against the log-scale priors), whether the per-pair
    translation offsets apply to it (``translation_offsets``: only for the relative residual, whose form
    ``relative_terms`` eliminates them), and ``evaluate`` (``ResidualFn``)."""

    name: str
    units: str
    sigma: float
    translation_offsets: bool
    evaluate: ResidualFn


def match_scales(ms: MatchSet, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scales ``(M,)`` of each match's frames I and J at log-scales ``a`` (N,), with ``|a|`` clipped to
    ``MAX_ABS_LOG_SCALE`` (trial steps of the optimizer stay finite)."""
    a = np.clip(a, -MAX_ABS_LOG_SCALE, MAX_ABS_LOG_SCALE)
    return np.exp(a)[ms.fi], np.exp(a)[ms.fj]


def _relative_core(ms: MatchSet, sI: np.ndarray, sJ: np.ndarray) -> tuple[np.ndarray, ...]:
    """The depth-relative residual at per-match scales ``sI``, ``sJ`` (M,): (r (3, M), sA, sB (3, M) the
    scaled rotated rays, hI, hJ (M,) half the scaled depths, invD (M,) = 1 / (hI + hJ))."""
    sA = sI * ms.A
    sB = sJ * ms.B
    hI = 0.5 * sI * ms.dI
    hJ = 0.5 * sJ * ms.dJ
    invD = 1.0 / (hI + hJ)
    r = sA - sB
    r += ms.dt
    r *= invD
    return r, sA, sB, hI, hJ, invD


def _relative_jacobians(r: np.ndarray, sA: np.ndarray, sB: np.ndarray, hI: np.ndarray, hJ: np.ndarray,
                        invD: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """dr/da_I, dr/da_J ``(3, M)`` of the relative residual from ``_relative_core``'s terms."""
    jI = sA - r * hI
    jI *= invD
    jJ = sB + r * hJ
    jJ *= -invD
    return jI, jJ


def relative_residuals(ms: MatchSet, a: np.ndarray, jacobians: bool = True
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The relative residual ``(3, M)`` (fraction of depth, no translation offsets) at log-scales ``a``
    (N,), and its derivatives with respect to a_I and a_J (each ``(3, M)``) when ``jacobians``."""
    r, sA, sB, hI, hJ, invD = _relative_core(ms, *match_scales(ms, a))
    if not jacobians:
        return r, None, None
    jI, jJ = _relative_jacobians(r, sA, sB, hI, hJ, invD)
    return r, jI, jJ


def world_residuals(ms: MatchSet, a: np.ndarray) -> np.ndarray:
    """The paper's world-frame gap ``s_i A - s_j B + dt`` ``(3, M)`` in metres at log-scales ``a`` (N,):
    the distance between a match's two scaled world points (reported as ``world_m_median``)."""
    sI, sJ = match_scales(ms, a)
    r = sI * ms.A - sJ * ms.B
    r += ms.dt
    return r


#: The production residual (see the module docstring).
RELATIVE = ResidualModel("relative", "fraction of depth", RELATIVE_SIGMA, True, relative_residuals)


@dataclass(frozen=True)
class FrameScaleOptions:
    """The tuning of ``optimize_frame_scales`` (log-scales unless a unit is named).

    huber_k: Huber threshold on the per-match residual norm (the residual's units). prior_sigma: weak prior on
    every log-scale toward 0 (s = 1). anchor: the frame whose log-scale gets a prior of ``anchor_sigma``, or
    "mean": the mean log-scale of each component gets a prior of ``anchor_sigma / sqrt(frames)`` (a depth
    source that is metric on average, with independent per-frame errors of about ``anchor_sigma``, fixes the
    absolute scale by all its frames, not by one), or None. min_matches: valid matches for a pair to be an
    edge; min_frames: frames of a component for it to be solved. max_iterations: Levenberg-Marquardt
    iterations per solve (Huber weights renewed at each). reject_outliers: after the Huber solve, drop matches
    beyond ``huber_k`` and solve again. sigma: expected inlier residual size that whitens the data against the
    priors (None: the residual's own). translation_sigma: uncertainty (m) of each pair's relative translation,
    a per-pair offset eliminated in closed form (residuals with ``translation_offsets`` only; None:
    translations exact): a pair's baseline fixes the absolute scale only as far as it exceeds it.
    residual: the residual model (``RELATIVE``). With the "mean" anchor, a component's mean log-scale is held
    at 0 (``PINNED_COMMON_SIGMA``: relative scales only) where its feature-match pairs' largest parallax
    (``pair_parallax``: baseline / median match depth) is below ``pin_parallax``, or where the free solve moved it
    by more than ``max_common`` (None: no limit). With parallax of a few %, the depth's non-scale error (a tilt,
    noise: a few % of the depth) is as large as the baseline in each pair's apparent offset, and the translation
    priors then pull every scale down (attenuation toward s = 0); a move beyond ``max_common`` of a source whose
    frames are metric on average (the anchor's premise) is the matched pixels' own depth error (matches on one
    object), not the frames' scale.
    """

    huber_k: float = DEFAULT_HUBER_K
    prior_sigma: float = DEFAULT_PRIOR_SIGMA
    anchor: Anchor = None
    anchor_sigma: float = DEFAULT_ANCHOR_SIGMA
    min_matches: int = DEFAULT_MIN_MATCHES
    min_frames: int = DEFAULT_MIN_FRAMES
    max_iterations: int = DEFAULT_MAX_ITERATIONS
    reject_outliers: bool = True
    sigma: float | None = None
    translation_sigma: float | None = DEFAULT_TRANSLATION_SIGMA
    residual: ResidualModel = RELATIVE
    pin_parallax: float = 0.0
    max_common: float | None = None

    def __post_init__(self) -> None:
        for name, val in (("huber_k", self.huber_k), ("prior_sigma", self.prior_sigma),
                          ("anchor_sigma", self.anchor_sigma), ("sigma", self.inlier_sigma)):
            if not (np.isfinite(val) and val > 0):
                raise InvalidInputError(f"{name} must be positive and finite, got {val}")
        if self.max_iterations < 1 or self.min_matches < 1 or self.min_frames < 2:
            raise InvalidInputError("max_iterations and min_matches must be >= 1 and min_frames >= 2")
        ts = self.translation_sigma
        if ts is not None and not (np.isfinite(ts) and ts > 0):
            raise InvalidInputError(f"translation_sigma must be positive and finite (m) or None, got {ts}")
        a = self.anchor
        if not (a is None or a == "mean" or (isinstance(a, int | np.integer) and not isinstance(a, bool))):
            raise InvalidInputError(f"anchor must be a frame index, 'mean' or None, got {a!r}")

    @property
    def inlier_sigma(self) -> float:
        """The whitening sigma in use: ``sigma``, else the residual's own."""
        return self.residual.sigma if self.sigma is None else float(self.sigma)

    @classmethod
    def for_map(cls, config: MapConfig, n_frames: int) -> FrameScaleOptions:
        """The options a map's ``config`` asks for, for a batch of ``n_frames`` frames (its
        ``frame_scale_anchor``: "mean", "middle" = frame ``n_frames // 2``, or "none")."""
        choice = config.frame_scale_anchor
        anchor: Anchor = "mean" if choice == "mean" else n_frames // 2 if choice == "middle" else None
        return cls(huber_k=config.huber_k, anchor=anchor, pin_parallax=config.frame_scale_pin_parallax,
                   max_common=config.frame_scale_max_common, anchor_sigma=config.frame_scale_anchor_sigma,
                   translation_sigma=config.frame_scale_translation_sigma)


def _norms(r: np.ndarray) -> np.ndarray:
    """Per-match norms ``(M,)`` of residuals ``(dim, M)``."""
    return np.sqrt(np.einsum("km,km->m", r, r))


def _stats(norms: np.ndarray, world_m: np.ndarray, units: str) -> dict[str, Any]:
    """median, mean, p90 of residual norms ``(M,)`` (``units``), the median world gap (m) and the count."""
    if len(norms) == 0:
        return {"median": float("nan"), "mean": float("nan"), "p90": float("nan"), "units": units,
                "world_m_median": float("nan"), "n": 0}
    return {"median": float(np.median(norms)), "mean": float(np.mean(norms)),
            "p90": float(np.percentile(norms, 90)), "units": units,
            "world_m_median": float(np.median(world_m)), "n": len(norms)}


#: ``robust_scale.NormalEquations`` with arrays: (cost, gradient (nc,), Hessian (nc, nc)).
_Linearization = tuple[float, np.ndarray, np.ndarray]


class _Objective:
    """The robust cost of one component as a function of its log-scales ``a`` (nc,).

    base_w ``(M,)``: prior weights (0 = rejected); huber_k: Huber threshold on |r| (None = least squares);
    inv_sigma: 1 / expected inlier residual; inv_tsig2 ``(P,)``: 1 / translation_sigma^2 (m^-2) per input
    pair, or None for no per-pair translation offsets. With offsets (residuals with ``translation_offsets``),
    every pair gets a nuisance 3-vector ``delta_p`` (m, world) added to its translation difference, with
    prior sigma ``translation_sigma``; it is eliminated in closed form (variable projection; its normal matrix
    is a multiple of I3), so the absolute scale is decided by a pair's baseline only to the extent the
    baseline exceeds the translation uncertainty, while relative scales keep their full information.
    """

    def __init__(self, ms: MatchSet, residual: ResidualModel, base_w: np.ndarray, huber_k: float | None,
                 inv_sigma: float, inv_tsig2: np.ndarray | None) -> None:
        self.ms = ms
        self.residual = residual
        self.base_w = base_w
        self.huber_k = huber_k
        self.inv_sigma = inv_sigma
        self.n_pairs = int(ms.pair.max()) + 1 if len(ms) else 0
        self.inv_tsig2 = None if inv_tsig2 is None else inv_tsig2[: self.n_pairs]
        # the paper's metres: the offsets would absorb the baseline term, its only defence against collapse
        self.use_offsets = self.inv_tsig2 is not None and residual.translation_offsets
        self.pair_i = np.zeros(self.n_pairs, np.int64)
        self.pair_j = np.zeros(self.n_pairs, np.int64)
        self.pair_i[ms.pair] = ms.fi
        self.pair_j[ms.pair] = ms.fj
        self._idx3 = (ms.pair[None, :] + self.n_pairs * np.arange(3)[:, None]).ravel()
        # GTSAM evaluates the error at an accepted step and then linearizes at the same values
        self._relative_terms = LastValueMemo(self._relative_terms_at)

    def _bincount3(self, weights: np.ndarray) -> np.ndarray:
        """Per-pair sums ``(3, P)`` of per-match 3-vectors ``(3, M)``."""
        return np.bincount(self._idx3, weights.ravel(), 3 * self.n_pairs).reshape(3, self.n_pairs)

    def _relative_terms_at(self, a: np.ndarray) -> tuple[tuple[np.ndarray, ...], float]:
        """Relative residuals with the least-squares offsets: ((r, sA, sB, hI, hJ, invD), offset cost)."""
        ms = self.ms
        inv_tsig2 = self.inv_tsig2
        assert inv_tsig2 is not None  # only called with offsets
        r, sA, sB, hI, hJ, invD = _relative_core(ms, *match_scales(ms, a))
        wm = self.base_w * self.inv_sigma**2 * invD
        h = np.bincount(ms.pair, wm * invD, self.n_pairs) + inv_tsig2
        delta = -self._bincount3(wm * r) / h  # (3, P) metres, world frame
        r += delta[:, ms.pair] * invD
        return (r, sA, sB, hI, hJ, invD), float(np.sum(inv_tsig2 * np.einsum("kp,kp->p", delta, delta)))

    def cost(self, a: np.ndarray) -> float:
        """sum 2 rho(|r|) / sigma^2 (+ offset prior)."""
        if self.use_offsets:
            terms, c_off = self._relative_terms(a)
            r = terms[0]
        else:
            r, _, _ = self.residual.evaluate(self.ms, a, False)
            c_off = 0.0
        c, _ = huber(_norms(r), self.huber_k)
        return float(self.base_w @ c) * self.inv_sigma**2 + c_off

    def linearize(self, a: np.ndarray) -> _Linearization:
        """(cost, IRLS gradient ``(nc,)``, IRLS Gauss-Newton Hessian ``(nc, nc)`` with the offsets
        eliminated by Schur complement), Huber weights psi(n)/n from the current residuals, all
        accumulated per frame pair with bincount (no loop over matches)."""
        ms = self.ms
        nc = len(a)
        if self.use_offsets:
            (r, sA, sB, hI, hJ, invD), c_off = self._relative_terms(a)
            jI, jJ = _relative_jacobians(r, sA, sB, hI, hJ, invD)
        else:
            r, jI_, jJ_ = self.residual.evaluate(ms, a, True)
            if jI_ is None or jJ_ is None:
                raise InvalidInputError(f"residual {self.residual.name!r} returned no Jacobians")
            jI, jJ = jI_, jJ_
            c_off = 0.0
        nrm = _norms(r)
        c, w = huber(nrm, self.huber_k)
        w = w * self.base_w * self.inv_sigma**2
        II = ms.fi * nc + ms.fi
        JJ = ms.fj * nc + ms.fj
        IJ = ms.fi * nc + ms.fj
        H = (np.bincount(II, w * np.einsum("km,km->m", jI, jI), nc * nc)
             + np.bincount(JJ, w * np.einsum("km,km->m", jJ, jJ), nc * nc)).reshape(nc, nc)
        HIJ = np.bincount(IJ, w * np.einsum("km,km->m", jI, jJ), nc * nc).reshape(nc, nc)
        H += HIJ + HIJ.T
        g = (np.bincount(ms.fi, w * np.einsum("km,km->m", jI, r), nc)
             + np.bincount(ms.fj, w * np.einsum("km,km->m", jJ, r), nc))
        if self.use_offsets and self.inv_tsig2 is not None:
            wd = w * invD  # (M,)
            h = np.bincount(ms.pair, wd * invD, self.n_pairs) + self.inv_tsig2
            GI = self._bincount3(wd * jI)
            GJ = self._bincount3(wd * jJ)
            pi, pj = self.pair_i, self.pair_j
            S = np.bincount(pi * nc + pi, np.einsum("kp,kp->p", GI, GI) / h, nc * nc)
            S += np.bincount(pj * nc + pj, np.einsum("kp,kp->p", GJ, GJ) / h, nc * nc)
            SIJ = np.bincount(pi * nc + pj, np.einsum("kp,kp->p", GI, GJ) / h, nc * nc).reshape(nc, nc)
            H -= S.reshape(nc, nc) + SIJ + SIJ.T
        return float(self.base_w @ c) * self.inv_sigma**2 + c_off, g, H

    def residuals(self, a: np.ndarray) -> np.ndarray:
        """Per-match residuals ``(dim, M)`` at ``a`` (with the offsets, when used)."""
        if self.use_offsets:
            return self._relative_terms(a)[0][0]
        return self.residual.evaluate(self.ms, a, False)[0]


@dataclass(frozen=True)
class _Priors:
    """The log-scale priors of one component of ``nc`` frames: ``info`` ``(nc,)`` per-frame information
    (weak prior toward 0 plus a one-frame anchor), ``w_mean`` the information of the mean log-scale
    (the "mean" anchor: ``nc / anchor_sigma^2``; 0 without it)."""

    info: np.ndarray
    w_mean: float

    def cost(self, a: np.ndarray) -> float:
        """sum info a^2 + w_mean mean(a)^2 at log-scales ``a`` (nc,)."""
        mean = float(a.mean())
        return float(self.info @ (a * a)) + self.w_mean * mean * mean

    def add_to(self, a: np.ndarray, eq: _Linearization) -> _Linearization:
        """The normal equations ``eq`` at ``a`` with the priors' cost, gradient and Hessian added (in place)."""
        cost, g, H = eq
        nc = len(a)
        mean = float(a.mean())
        g = g + self.info * a + self.w_mean * mean / nc
        H[np.diag_indices(nc)] += self.info
        H += self.w_mean / nc**2
        return cost + self.cost(a), g, H


def pair_parallax(ms: MatchSet, absolute: np.ndarray) -> float:
    """The largest parallax of the pairs in ``ms`` whose baselines tie the absolute scale (``absolute`` ``(P,)``
    bool per input pair: feature matches, not dense transfers): ``|t_i - t_j|`` over the pair's median match
    depth (unitless; 0 without such a pair)."""
    sel = absolute[ms.pair]
    if not sel.any():
        return 0.0
    pair = ms.pair[sel]
    b = np.sqrt(np.einsum("km,km->m", ms.dt[:, sel], ms.dt[:, sel]))
    d = 0.5 * (ms.dI[sel] + ms.dJ[sel])
    order = np.argsort(pair, kind="stable")
    pair, b, d = pair[order], b[order], d[order]
    starts = np.flatnonzero(np.r_[True, pair[1:] != pair[:-1]])
    med = np.array([np.median(x) for x in np.split(d, starts[1:])])  # a loop over the few pairs
    return float(np.max(b[starts] / np.maximum(med, 1e-9)))


def _solve_component(ms: MatchSet, nc: int, anchor_local: int | None, opts: FrameScaleOptions,
                     inv_tsig2: np.ndarray | None, pin_common: bool = False) -> tuple[np.ndarray, int, np.ndarray]:
    """Robust solve of one component of ``nc`` frames (ms indexes frames locally, 0..nc-1; ``anchor_local``:
    the anchored frame's local index) -> (log-scales (nc,), Levenberg-Marquardt iterations, final residuals
    ``(dim, M)``).

    One GTSAM problem with a single compressed factor over the component's log-scales
    (``robust_scale.compressed_factor``), Huber IRLS weights renewed at each linearization. With
    ``reject_outliers`` the first (Huber) solve runs without translation offsets and only finds the outliers;
    a second solve on the matches it left within ``huber_k`` (the others get weight 0, so gross outliers do
    not bias the result by their bounded pull) uses the full model. ``pin_common``: the mean log-scale is
    held at 0 (sigma ``PINNED_COMMON_SIGMA``) instead of the mean anchor's ``anchor_sigma / sqrt(nc)``.
    """
    info = np.full(nc, 1.0 / opts.prior_sigma**2)
    if anchor_local is not None:
        info[anchor_local] += 1.0 / opts.anchor_sigma**2
    # mean anchor: the mean log-scale of the component ~ N(0, (anchor_sigma / sqrt(nc))^2), a rank-one term
    mean_sigma = PINNED_COMMON_SIGMA * np.sqrt(nc) if pin_common else opts.anchor_sigma
    priors = _Priors(info, nc / mean_sigma**2 if opts.anchor == "mean" else 0.0)
    inv_sigma = 1.0 / opts.inlier_sigma
    keys = list(range(nc))

    def read(values: gtsam.Values) -> np.ndarray:
        return np.array([values.atDouble(c) for c in keys])

    def solve(a0: np.ndarray, base_w: np.ndarray, tsig2: np.ndarray | None, rel_tol: float = FINAL_PASS_REL_TOL
              ) -> tuple[np.ndarray, int, _Objective]:
        obj = _Objective(ms, opts.residual, base_w, opts.huber_k, inv_sigma, tsig2)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(compressed_factor(keys, read, lambda a: obj.cost(a) + priors.cost(a),
                                    lambda a: priors.add_to(a, obj.linearize(a))))
        init = gtsam.Values()
        for c in keys:
            init.insert(c, float(a0[c]))
        sol, iters = levenberg_marquardt(graph, init, max_iterations=opts.max_iterations, relative_tol=rel_tol,
                                         absolute_tol=ABSOLUTE_COST_TOL)
        return read(sol), iters, obj

    if not opts.reject_outliers:
        a, iters, obj = solve(np.zeros(nc), ms.w, inv_tsig2)
        return a, iters, obj.residuals(a)
    # 1. Huber solve without translation offsets: finds the outliers (and is cheaper)
    a, iters, obj = solve(np.zeros(nc), ms.w, None, OUTLIER_PASS_REL_TOL)
    keep = _norms(obj.residuals(a)) <= opts.huber_k
    # 2. the full model on the inliers, from the prior mean (where offsets are used, their closed-form
    #    elimination is exact here: every kept residual starts inside the quadratic zone of the kernel)
    if keep.any() and (inv_tsig2 is not None or not keep.all()):
        a, it2, obj = solve(np.zeros(nc) if inv_tsig2 is not None else a, ms.w * keep, inv_tsig2)
        iters += it2
    return a, iters, obj.residuals(a)


@dataclass
class _Solved:
    """What the per-component solves left: scales (N,), optimized (N,) bool, Levenberg-Marquardt
    iterations, which matches were in solved components (M,) bool and their final residual norms (M,)."""

    scales: np.ndarray
    optimized: np.ndarray
    iterations: int
    solved_mask: np.ndarray
    final_norm: np.ndarray
    skipped: list[list[int]] = field(default_factory=list)
    parallax: list[float] = field(default_factory=list)
    pinned: list[dict] = field(default_factory=list)


def _solve_components(ms: MatchSet, n: int, components: list[list[int]], opts: FrameScaleOptions,
                      inv_tsig2: np.ndarray | None, absolute: np.ndarray) -> _Solved:
    """Solve every component of at least ``min_frames`` frames on its own (a loop over the few components,
    vectorized over matches); the others keep s = 1."""
    out = _Solved(np.ones(n), np.zeros(n, bool), 0, np.zeros(len(ms), bool), np.zeros(len(ms)))
    comp_of = np.full(n, -1)
    for c, frames in enumerate(components):
        comp_of[frames] = c
    one_frame = opts.anchor if isinstance(opts.anchor, int | np.integer) else None
    for c, frames in enumerate(components):
        if len(frames) < opts.min_frames:
            if len(frames) > 1:
                out.skipped.append(frames)
            continue
        if len(frames) == n:
            sel = np.ones(len(ms), bool)
            sub = ms
        else:
            sel = comp_of[ms.fi] == c
            sub = ms.take(sel)
            local = np.full(n, -1)
            local[frames] = np.arange(len(frames))
            sub.fi = local[sub.fi]
            sub.fj = local[sub.fj]
        anchor_local = frames.index(int(one_frame)) if one_frame is not None and one_frame in frames else None
        mean_anchor = opts.anchor == "mean" and opts.residual.translation_offsets
        parallax = pair_parallax(sub, absolute)
        out.parallax.append(parallax)
        pin = bool(mean_anchor and parallax < opts.pin_parallax)
        a, it, r_fin = _solve_component(sub, len(frames), anchor_local, opts, inv_tsig2, pin)
        move = float(a.mean())
        if mean_anchor and not pin and opts.max_common is not None and abs(move) > opts.max_common:
            a, it2, r_fin = _solve_component(sub, len(frames), anchor_local, opts, inv_tsig2, True)
            it += it2
            out.pinned.append({"frames": frames, "why": f"common move {move:.4f} beyond {opts.max_common}"})
        elif pin:
            out.pinned.append({"frames": frames, "why": f"parallax {parallax:.4f} < {opts.pin_parallax}"})
        out.final_norm[sel] = _norms(r_fin)
        out.iterations += it
        out.scales[frames] = np.exp(a)
        out.optimized[frames] = True
        out.solved_mask |= sel
    return out


def optimize_frame_scales(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                          pairs: Sequence[PairMatches], options: FrameScaleOptions | None = None
                          ) -> FrameScaleResult:
    """Per-frame depth scales of a submap from sparse (and dense) matches, poses fixed.

    depth ``(N, h, w)`` z-depth (m), valid ``(N, h, w)`` bool, K ``(N, 3, 3)`` intrinsics of the depth
    maps, T_world_cam ``(N, 4, 4)`` camera-to-world (m). Depth is looked up bilinearly (nearest pixel at
    depth edges); matches invalid at either end are dropped. Pairs with fewer than ``min_matches`` usable
    matches are not edges; components of the remaining graph with fewer than ``min_frames`` frames keep
    s = 1. ``options``: the tuning (``FrameScaleOptions``; None: the defaults).
    """
    opts = FrameScaleOptions() if options is None else options
    depth, valid, K, T = _validate(depth, valid, K, T_world_cam, pairs)
    n = depth.shape[0]
    if isinstance(opts.anchor, int | np.integer) and not 0 <= int(opts.anchor) < n:
        raise InvalidInputError(f"anchor must be a frame index in [0, {n}), got {opts.anchor}")
    units = opts.residual.units
    ms_all = _gather(depth, valid, K, T, list(pairs))
    counts = np.bincount(ms_all.pair, minlength=len(pairs)) if len(pairs) else np.zeros(0, np.int64)
    edge_ok = counts >= opts.min_matches
    edges = [(int(p.i), int(p.j)) for p, ok in zip(pairs, edge_ok, strict=True) if ok]
    components = connected_components(list(range(n)), edges)
    ms = ms_all.take(edge_ok[ms_all.pair]) if len(ms_all) and not edge_ok.all() else ms_all

    def unsolved(reason: str) -> FrameScaleResult:
        st = _stats(np.zeros(0), np.zeros(0), units)
        return FrameScaleResult(np.ones(n), np.zeros(n, bool), reason, 0, 0, 0, st, dict(st), components,
                                opts.residual.name, {"pair_matches": counts.tolist()})

    if n < opts.min_frames:
        return unsolved(f"{n} frames < min_frames={opts.min_frames}: scales kept at 1")
    if not edges:
        return unsolved(f"no pair with >= {opts.min_matches} valid matches ({len(pairs)} pairs given): "
                        "scales kept at 1")
    # per pair: dense correspondences carry no absolute scale (DENSE_TRANSLATION_SIGMA)
    ts = opts.translation_sigma
    inv_tsig2 = None if ts is None else 1.0 / np.array(
        [DENSE_TRANSLATION_SIGMA if p.kind == "dense" else ts for p in pairs] or [ts]) ** 2
    absolute = np.array([p.kind != "dense" for p in pairs], bool)
    sv = _solve_components(ms, n, components, opts, inv_tsig2, absolute)
    if not sv.optimized.any():
        return unsolved(f"no connected component with >= {opts.min_frames} frames (components {components}): "
                        "scales kept at 1")
    return _result(ms, sv, components, counts, opts)


def _result(ms: MatchSet, sv: _Solved, components: list[list[int]], counts: np.ndarray,
            opts: FrameScaleOptions) -> FrameScaleResult:
    """The result of solved components: residual statistics at s = 1 and at the solution over the matches
    of solved components, which frames were left alone and why."""
    n = len(sv.scales)
    used = ms if sv.solved_mask.all() else ms.take(sv.solved_mask)
    a_all = np.log(sv.scales)
    evaluate = opts.residual.evaluate
    r0 = evaluate(used, np.zeros(n), False)[0]
    r1 = evaluate(used, a_all, False)[0]
    lonely = [f for f in range(n) if not sv.optimized[f]]
    reason = "ok" if not lonely else (
        f"frames {lonely} kept at s = 1 (components with < {opts.min_frames} frames or no usable pair: "
        f"{[g for g in components if not sv.optimized[g[0]]]})")
    units = opts.residual.units
    return FrameScaleResult(
        scales=sv.scales, optimized=sv.optimized, reason=reason, iterations=sv.iterations, n_matches=len(used),
        n_inliers=int(np.sum(sv.final_norm[sv.solved_mask] <= opts.huber_k)),
        residual_before=_stats(_norms(r0), _norms(world_residuals(used, np.zeros(n))), units),
        residual_after=_stats(_norms(r1), _norms(world_residuals(used, a_all)), units),
        components=components, formulation=opts.residual.name,
        diagnostics={"pair_matches": counts.tolist(), "skipped_components": sv.skipped,
                     "sigma": opts.inlier_sigma, "translation_sigma": opts.translation_sigma,
                     "parallax": sv.parallax, "common_pinned": sv.pinned},
    )
