"""Frame-level scale optimization inside a submap (method step 5), solved with GTSAM.

One log-scale ``a_i`` per frame (``s_i = exp(a_i)`` multiplies frame i's depth). Poses ``T_world_cam``
stay fixed. Each sparse match ``(u_i, u_j)`` between frames i and j gives a residual. The problem is
solved per connected component of the match graph with ONE ``gtsam.CustomFactor`` per component: its
callback evaluates every residual, Jacobian and prior in numpy and hands GTSAM an equivalent
compressed square-root linearization (``nc + 1`` rows), so there is no Python callback per match.
Robustness is per match: Huber weights psi(|r|)/|r| are recomputed from the current residuals at every
linearization (IRLS, as GTSAM's robust noise models do), then matches left beyond ``huber_k`` are
rejected and the problem is solved again on the inliers.

Formulations (``formulation=``), with ``X_i = pi^-1(u_i, D_i(u_i); K_i)``, ``A = R_i X_i``,
``B = R_j X_j`` and ``dt = t_i - t_j``:

- ``"world3d"`` (the paper): ``r = s_i A - s_j B + dt`` in metres. With equal scales and depth noise
  ``n`` it is ``(1 - s) dt + s n``: noise comparable to the baseline pulls ``s`` toward 0.
- ``"relative"`` (default): the same vector divided by the mean scaled depth of the match,
  ``r = (s_i A - s_j B + dt + delta_ij) / (0.5 (s_i d_i + s_j d_j))`` (unitless, fraction of depth).
  With equal scales it is ``((1/s - 1) dt + delta / s) / d + n / d``: the noise term no longer shrinks
  with ``s``, so collapse is not rewarded. ``delta_ij`` is a per-pair translation offset with prior
  ``translation_sigma`` (metres), eliminated in closed form: the relative scales keep all their
  information, while the absolute scale is set by a pair's baseline only as far as the baseline
  exceeds the translation uncertainty (elsewhere the weak prior toward s = 1 decides).
- ``"logdepth"``: log-depth consistency after transfer, both ways:
  ``log z_j(s_i X_i transferred into j) - log(s_j d_j)`` and the same from j into i.

``scarf_service.bench.stages.compare_formulations`` and ``bench_7scenes_frame_scale`` measure them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import validate_pose

Formulation = Literal["relative", "world3d", "logdepth"]
FORMULATIONS: tuple[str, ...] = ("relative", "world3d", "logdepth")

DEFAULT_HUBER_K = 0.1
DEFAULT_PRIOR_SIGMA = 1.0  # log-scale; weak: a factor e away from 1 costs one sigma
DEFAULT_ANCHOR_SIGMA = 0.05  # log-scale; the authors' configuration
DEFAULT_MIN_MATCHES = 20  # valid matches for a pair to count as an edge
DEFAULT_MIN_FRAMES = 3  # frames of a component for it to be optimized
DEFAULT_MAX_ITERATIONS = 20  # Levenberg-Marquardt iterations per solve (Huber weights renewed at each)
OUTLIER_PASS_REL_TOL = 1e-4  # the first (Huber) solve only has to tell inliers from outliers
MAX_ABS_LOG_SCALE = 5.0  # residuals are evaluated with |a| clipped to this (s in [0.0067, 148])
DEFAULT_TRANSLATION_SIGMA = 0.02  # m: uncertainty of a pair's relative translation (SLAM, ~2 cm)
#: m: the translation offset of a pair of dense correspondences is as good as free: a transfer of frame i's depth
#: into j is where i's (wrongly scaled) point lands, so it says how the two depths compare (relative scale) but
#: nothing trustworthy about the absolute scale (measured: with the 2 cm of feature matches they moved whole
#: GFM-corrupted submaps by 2-9 %); the absolute scale stays with the feature matches and the anchor.
DENSE_TRANSLATION_SIGMA = 10.0
# Expected inlier residual size per formulation (its units): whitens the data against the log-scale priors.
DEFAULT_SIGMA: dict[str, float] = {"relative": 0.02, "world3d": 0.05, "logdepth": 0.02}
_DIM: dict[str, int] = {"relative": 3, "world3d": 3, "logdepth": 2}
BILINEAR_REL_TOL = 0.05  # neighbouring depths within 5 % of each other are interpolated, else nearest
_MIN_TRANSFER_Z = 1e-3  # metres; transferred depths below this are clamped (logdepth)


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
    norm (formulation units, see ``units``; without translation offsets) and ``world_m_median``, the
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
    formulation: str = "relative"
    diagnostics: dict = field(default_factory=dict)


@dataclass
class _MatchSet:
    """All usable matches of a submap, concatenated. fi, fj ``(M,)`` frame indices (I, J below);
    A, B ``(3, M)`` camera points rotated into the world frame; dt ``(3, M)`` = t_I - t_J;
    dI, dJ ``(M,)`` depths (m); zI, zJ ``(3, M)`` optical axes (world) of frames I and J;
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

    def take(self, m: np.ndarray) -> _MatchSet:
        """The matches selected by ``m`` (bool or index array over M)."""
        return _MatchSet(*(getattr(self, f)[..., m] for f in self.__dataclass_fields__))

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
            pairs: Sequence[PairMatches]) -> _MatchSet:
    """Concatenate the pairs' matches, look up depth at both ends, keep those valid at both."""
    h, w = depth.shape[1:]
    sizes = np.array([len(p.uv_i) for p in pairs], np.int64)
    if sizes.sum() == 0:
        z3 = np.zeros((3, 0))
        z1 = np.zeros(0)
        zi = np.zeros(0, np.int64)
        return _MatchSet(zi, zi, z3, z3, z3, z1, z1, z3, z3, z1, zi)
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
    return _MatchSet(fi, fj, A.T.copy(), B.T.copy(), dt.T.copy(), dI, dJ, T[fi, :3, 2].T.copy(),
                     T[fj, :3, 2].T.copy(), wts, pair)


def _relative_core(ms: _MatchSet, sI: np.ndarray, sJ: np.ndarray) -> tuple[np.ndarray, ...]:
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


def _residuals(ms: _MatchSet, a: np.ndarray, formulation: str, jacobians: bool = True
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Residuals ``(dim, M)`` at log-scales ``a`` (indexed like ms.fi/ms.fj) and their derivatives with
    respect to a_I and a_J, each ``(dim, M)`` (component-major: contiguous rows, fast broadcasting)."""
    a = np.clip(a, -MAX_ABS_LOG_SCALE, MAX_ABS_LOG_SCALE)  # trial steps of the optimizer stay finite
    sI = np.exp(a)[ms.fi]
    sJ = np.exp(a)[ms.fj]
    if formulation == "world3d":
        sA = sI * ms.A
        sB = sJ * ms.B
        r = sA - sB
        r += ms.dt
        if not jacobians:
            return r, None, None
        return r, sA, -sB
    if formulation == "relative":
        r, sA, sB, hI, hJ, invD = _relative_core(ms, sI, sJ)
        if not jacobians:
            return r, None, None
        jI = sA - r * hI
        jI *= invD
        jJ = sB + r * hJ
        jJ *= -invD
        return r, jI, jJ
    # logdepth: z-depth of frame i's point in frame j, and of frame j's point in frame i
    aI = np.einsum("km,km->m", ms.zJ, ms.A)  # optical axis of J . R_I X_I
    bI = np.einsum("km,km->m", ms.zJ, ms.dt)
    aJ = np.einsum("km,km->m", ms.zI, ms.B)
    bJ = -np.einsum("km,km->m", ms.zI, ms.dt)
    zIJ = np.maximum(sI * aI + bI, _MIN_TRANSFER_Z)
    zJI = np.maximum(sJ * aJ + bJ, _MIN_TRANSFER_Z)
    r = np.stack([np.log(zIJ / (sJ * ms.dJ)), np.log(zJI / (sI * ms.dI))])
    if not jacobians:
        return r, None, None
    gI = sI * aI / zIJ
    gJ = sJ * aJ / zJI
    minus = -np.ones_like(gI)
    return r, np.stack([gI, minus]), np.stack([minus, gJ])


def _norms(r: np.ndarray) -> np.ndarray:
    """Per-match norms ``(M,)`` of residuals ``(dim, M)``."""
    return np.sqrt(np.einsum("km,km->m", r, r))


def _stats(norms: np.ndarray, world_m: np.ndarray, units: str) -> dict:
    if len(norms) == 0:
        return {"median": float("nan"), "mean": float("nan"), "p90": float("nan"), "units": units,
                "world_m_median": float("nan"), "n": 0}
    return {"median": float(np.median(norms)), "mean": float(np.mean(norms)),
            "p90": float(np.percentile(norms, 90)), "units": units,
            "world_m_median": float(np.median(world_m)), "n": len(norms)}


def _components(n: int, edges: list[tuple[int, int]]) -> list[list[int]]:
    """Connected components (sorted frame lists, ordered by smallest frame) of an undirected graph."""
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in edges:  # one step per pair, not per match
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    groups: dict[int, list[int]] = {}
    for f in range(n):
        groups.setdefault(find(f), []).append(f)
    return sorted(groups.values(), key=lambda g: g[0])


def _huber(nrm: np.ndarray, k: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Per-match (2 rho(n), IRLS weight psi(n)/n) of the Huber kernel on residual norms ``n``."""
    if k is None:
        return nrm * nrm, np.ones_like(nrm)
    inl = nrm <= k
    return np.where(inl, nrm * nrm, 2.0 * k * nrm - k * k), np.where(inl, 1.0, k / np.maximum(nrm, 1e-300))


@dataclass
class _Objective:
    """The robust cost of one component as a function of its log-scales.

    base_w ``(M,)``: prior weights (0 = rejected); huber_k: Huber threshold on |r| (None = least
    squares); inv_sigma: 1 / expected inlier residual; inv_tsig2: 1 / translation_sigma^2 (m^-2), or
    None for no per-pair translation offsets. With offsets, every pair gets a nuisance 3-vector
    ``delta_p`` (m, world) added to its translation difference, with prior sigma ``translation_sigma``;
    it is eliminated in closed form (variable projection; its normal matrix is a multiple of I3), so
    the absolute scale is decided by a pair's baseline only to the extent the baseline exceeds the
    translation uncertainty, while relative scales keep their full information.
    """

    ms: _MatchSet
    formulation: str
    base_w: np.ndarray
    huber_k: float | None
    inv_sigma: float
    inv_tsig2: float | np.ndarray | None

    def __post_init__(self) -> None:
        self.n_pairs = int(self.ms.pair.max()) + 1 if len(self.ms) else 0
        if isinstance(self.inv_tsig2, np.ndarray):  # one prior per input pair
            self.inv_tsig2 = self.inv_tsig2[: self.n_pairs]
        # world3d: the offsets would absorb the baseline term, its only defence against collapse
        self.use_offsets = self.inv_tsig2 is not None and self.formulation == "relative"
        if self.use_offsets:
            self.pair_i = np.zeros(self.n_pairs, np.int64)
            self.pair_j = np.zeros(self.n_pairs, np.int64)
            self.pair_i[self.ms.pair] = self.ms.fi
            self.pair_j[self.ms.pair] = self.ms.fj
            self._idx3 = (self.ms.pair[None, :] + self.n_pairs * np.arange(3)[:, None]).ravel()

    def _bincount3(self, weights: np.ndarray) -> np.ndarray:
        """Per-pair sums ``(3, P)`` of per-match 3-vectors ``(3, M)``."""
        return np.bincount(self._idx3, weights.ravel(), 3 * self.n_pairs).reshape(3, self.n_pairs)

    def _relative_terms(self, a: np.ndarray) -> tuple[np.ndarray, ...]:
        """Relative residuals with the least-squares offsets: (r, sA, sB, hI, hJ, invD, offset cost).

        Memoized for the last ``a``: GTSAM evaluates the error at an accepted step and then linearizes at
        the same values. Callers only read the returned arrays."""
        key = np.asarray(a, np.float64).tobytes()
        cached = getattr(self, "_memo", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        terms = self._relative_terms_at(a)
        self._memo = (key, terms)
        return terms

    def _relative_terms_at(self, a: np.ndarray) -> tuple[np.ndarray, ...]:
        ms = self.ms
        a = np.clip(a, -MAX_ABS_LOG_SCALE, MAX_ABS_LOG_SCALE)
        r, sA, sB, hI, hJ, invD = _relative_core(ms, np.exp(a)[ms.fi], np.exp(a)[ms.fj])
        wm = self.base_w * self.inv_sigma**2 * invD
        h = np.bincount(ms.pair, wm * invD, self.n_pairs) + self.inv_tsig2
        delta = -self._bincount3(wm * r) / h  # (3, P) metres, world frame
        r += delta[:, ms.pair] * invD
        return r, sA, sB, hI, hJ, invD, float(np.sum(self.inv_tsig2 * np.einsum("kp,kp->p", delta, delta)))

    def cost(self, a: np.ndarray) -> float:
        """sum 2 rho(|r|) / sigma^2 (+ offset prior)."""
        if self.use_offsets:
            r, *_, c_off = self._relative_terms(a)
        else:
            r, _, _ = _residuals(self.ms, a, self.formulation, jacobians=False)
            c_off = 0.0
        c, _ = _huber(_norms(r), self.huber_k)
        return float(self.base_w @ c) * self.inv_sigma**2 + c_off

    def linearize(self, a: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(cost, IRLS gradient ``(nc,)``, IRLS Gauss-Newton Hessian ``(nc, nc)`` with the offsets
        eliminated by Schur complement), Huber weights psi(n)/n from the current residuals, all
        accumulated per frame pair with bincount (no loop over matches)."""
        ms = self.ms
        nc = len(a)
        if self.use_offsets:
            r, sA, sB, hI, hJ, invD, c_off = self._relative_terms(a)
            jI = sA - r * hI
            jI *= invD
            jJ = sB + r * hJ
            jJ *= -invD
        else:
            r, jI, jJ = _residuals(ms, a, self.formulation)
            assert jI is not None and jJ is not None
            c_off = 0.0
        nrm = _norms(r)
        c, w = _huber(nrm, self.huber_k)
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
        if self.use_offsets:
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
            return self._relative_terms(a)[0]
        return _residuals(self.ms, a, self.formulation, jacobians=False)[0]


def _solve_component(ms: _MatchSet, frames: list[int], formulation: str, *, huber_k: float, sigma: float,
                     prior_sigma: float, anchor: int | None, anchor_sigma: float, max_iterations: int,
                     reject_outliers: bool, translation_sigma: float | np.ndarray | None, mean_anchor: bool = False
                     ) -> tuple[np.ndarray, int, np.ndarray]:
    """Robust solve of one component (ms indexes frames locally, 0..len(frames)-1) -> (log-scales,
    Levenberg-Marquardt iterations, final residuals ``(dim, M)``).

    One GTSAM problem with a single ``CustomFactor`` over the component's log-scales. Its callback
    evaluates every residual in numpy and, as GTSAM's own robust noise models do, recomputes the Huber
    IRLS weights at each linearization; it returns the linearization in compressed square-root form,
    ``nc + 1`` rows ``[L^T; 0]`` and ``[L^-1 g; sqrt(cost - |L^-1 g|^2)]`` with ``L L^T = H``: the same
    cost, gradient and Gauss-Newton Hessian as the full ``M dim``-row system. With ``reject_outliers``
    the first (Huber) solve runs without translation offsets and only finds the outliers; a second
    solve on the matches it left within ``huber_k`` (the others get weight 0, so gross outliers do not
    bias the result by their bounded pull) uses the full model.
    """
    nc = len(frames)
    anchor_local = frames.index(anchor) if anchor is not None and anchor in frames else None
    prior_info = np.full(nc, 1.0 / prior_sigma**2)
    if anchor_local is not None:
        prior_info[anchor_local] += 1.0 / anchor_sigma**2
    # mean anchor: the mean log-scale of the component ~ N(0, (anchor_sigma / sqrt(nc))^2), a rank-one term
    w_mean = nc / anchor_sigma**2 if mean_anchor else 0.0
    inv_sigma = 1.0 / sigma
    inv_tsig2 = None if translation_sigma is None else 1.0 / translation_sigma**2

    def make_error(obj: _Objective):
        def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
            a = np.array([values.atDouble(c) for c in range(nc)])
            out = np.zeros(nc + 1)
            mean = float(a.mean())
            prior_cost = float(prior_info @ (a * a)) + w_mean * mean * mean
            if H is None:
                out[nc] = np.sqrt(obj.cost(a) + prior_cost)
                return out
            cost, g, Hm = obj.linearize(a)
            g = g + prior_info * a + w_mean * mean / nc
            Hm[np.diag_indices(nc)] += prior_info
            Hm += w_mean / nc**2
            L = np.linalg.cholesky(Hm)
            top = np.linalg.solve(L, g)
            out[:nc] = top
            out[nc] = np.sqrt(max(cost + prior_cost - float(top @ top), 0.0))
            Jc = np.zeros((nc + 1, nc))
            Jc[:nc] = L.T
            for c in range(nc):
                H[c] = Jc[:, c: c + 1].copy()
            return out

        return error

    noise = gtsam.noiseModel.Unit.Create(nc + 1)

    def solve(a0: np.ndarray, base_w: np.ndarray, tsig2: float | None, rel_tol: float = 1e-9
              ) -> tuple[np.ndarray, int, _Objective]:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(rel_tol)
        params.setAbsoluteErrorTol(1e-14)
        graph = gtsam.NonlinearFactorGraph()
        obj = _Objective(ms, formulation, base_w, huber_k, inv_sigma, tsig2)
        graph.add(gtsam.CustomFactor(noise, list(range(nc)), make_error(obj)))
        init = gtsam.Values()
        for c in range(nc):
            init.insert(c, float(a0[c]))
        opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
        sol = opt.optimize()
        return np.array([sol.atDouble(c) for c in range(nc)]), int(opt.iterations()), obj

    if not reject_outliers:
        a, iters, obj = solve(np.zeros(nc), ms.w, inv_tsig2)
        return a, iters, obj.residuals(a)
    # 1. Huber solve without translation offsets: finds the outliers (and is cheaper)
    a, iters, obj = solve(np.zeros(nc), ms.w, None, OUTLIER_PASS_REL_TOL)
    keep = _norms(obj.residuals(a)) <= huber_k
    # 2. the full model on the inliers, from the prior mean (where offsets are used, their closed-form
    #    elimination is exact here: every kept residual starts inside the quadratic zone of the kernel)
    if keep.any() and (inv_tsig2 is not None or not keep.all()):
        a, it2, obj = solve(np.zeros(nc) if inv_tsig2 is not None else a, ms.w * keep, inv_tsig2)
        iters += it2
    return a, iters, obj.residuals(a)


def optimize_frame_scales(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                          pairs: Sequence[PairMatches], *, huber_k: float = DEFAULT_HUBER_K,
                          prior_sigma: float = DEFAULT_PRIOR_SIGMA, anchor: int | None = None,
                          anchor_sigma: float = DEFAULT_ANCHOR_SIGMA, mean_anchor: bool = False,
                          min_matches: int = DEFAULT_MIN_MATCHES,
                          min_frames: int = DEFAULT_MIN_FRAMES, max_iterations: int = DEFAULT_MAX_ITERATIONS,
                          reject_outliers: bool = True, formulation: Formulation = "relative",
                          sigma: float | None = None,
                          translation_sigma: float | None = DEFAULT_TRANSLATION_SIGMA) -> FrameScaleResult:
    """Per-frame depth scales of a submap from sparse matches, poses fixed.

    depth ``(N, h, w)`` z-depth (m), valid ``(N, h, w)`` bool, K ``(N, 3, 3)`` intrinsics of the depth
    maps, T_world_cam ``(N, 4, 4)`` camera-to-world. Depth is looked up bilinearly (nearest pixel at
    depth edges); matches invalid at either end are dropped. Pairs with fewer than ``min_matches`` usable
    matches are not edges; components of the remaining graph with fewer than ``min_frames`` frames keep
    s = 1. ``huber_k``: Huber threshold on the per-match residual norm (formulation units);
    ``prior_sigma``: weak prior on every log-scale toward 0 (s = 1); ``anchor``: frame whose log-scale
    gets a prior of ``anchor_sigma`` (None: none; the relative formulation needs none); ``mean_anchor``:
    instead, the mean log-scale of each component gets a prior of ``anchor_sigma / sqrt(frames)``: a depth
    source that is metric on average (independent per-frame scale errors of about ``anchor_sigma``) fixes
    the absolute scale by all its frames, not by one;
    ``max_iterations``: Levenberg-Marquardt iterations per solve (Huber weights renewed at each);
    ``reject_outliers``: after the Huber solve, drop matches beyond ``huber_k`` and solve again;
    ``sigma``: expected inlier residual size that whitens the data against the priors (default per
    formulation, ``DEFAULT_SIGMA``); ``translation_sigma``: uncertainty (m) of each pair's relative
    translation, modelled by a per-pair offset eliminated in closed form (relative formulation only;
    None: translations exact). It decides how much the baselines, rather than the prior, fix the absolute
    scale: a pair's baseline counts only as far as it exceeds ``translation_sigma``.
    """
    if formulation not in FORMULATIONS:
        raise InvalidInputError(f"formulation must be one of {list(FORMULATIONS)}, got {formulation!r}")
    for name, val in (("huber_k", huber_k), ("prior_sigma", prior_sigma), ("anchor_sigma", anchor_sigma)):
        if not (np.isfinite(val) and val > 0):
            raise InvalidInputError(f"{name} must be positive and finite, got {val}")
    if max_iterations < 1 or min_matches < 1 or min_frames < 2:
        raise InvalidInputError("max_iterations and min_matches must be >= 1 and min_frames >= 2")
    depth, valid, K, T = _validate(depth, valid, K, T_world_cam, pairs)
    n = depth.shape[0]
    if anchor is not None and not 0 <= int(anchor) < n:
        raise InvalidInputError(f"anchor must be a frame index in [0, {n}), got {anchor}")
    if anchor is not None and mean_anchor:
        raise InvalidInputError("give either anchor (one frame) or mean_anchor (all frames), not both")
    sig = DEFAULT_SIGMA[formulation] if sigma is None else float(sigma)
    if not (np.isfinite(sig) and sig > 0):
        raise InvalidInputError(f"sigma must be positive and finite, got {sigma}")
    if translation_sigma is not None and not (np.isfinite(translation_sigma) and translation_sigma > 0):
        raise InvalidInputError(f"translation_sigma must be positive and finite (m) or None, "
                                f"got {translation_sigma}")
    # per pair: dense correspondences carry no absolute scale (DENSE_TRANSLATION_SIGMA)
    tsig = None if translation_sigma is None else np.array(
        [DENSE_TRANSLATION_SIGMA if p.kind == "dense" else translation_sigma for p in pairs] or [translation_sigma])
    units = "m" if formulation == "world3d" else ("log" if formulation == "logdepth" else "fraction of depth")

    scales = np.ones(n)
    optimized = np.zeros(n, bool)
    ms_all = _gather(depth, valid, K, T, list(pairs))
    counts = np.bincount(ms_all.pair, minlength=len(pairs)) if len(pairs) else np.zeros(0, np.int64)
    edge_ok = counts >= min_matches
    edges = [(int(p.i), int(p.j)) for p, ok in zip(pairs, edge_ok, strict=True) if ok]
    components = _components(n, edges)
    ms = ms_all.take(edge_ok[ms_all.pair]) if len(ms_all) and not edge_ok.all() else ms_all

    def empty(reason: str) -> FrameScaleResult:
        st = _stats(np.zeros(0), np.zeros(0), units)
        return FrameScaleResult(scales, optimized, reason, 0, 0, 0, st, dict(st), components, formulation,
                                {"pair_matches": counts.tolist()})

    if n < min_frames:
        return empty(f"{n} frames < min_frames={min_frames}: scales kept at 1")
    if not edges:
        return empty(f"no pair with >= {min_matches} valid matches ({len(pairs)} pairs given): "
                     "scales kept at 1")

    skipped: list[list[int]] = []
    iterations = 0
    comp_of = np.full(n, -1)
    for c, frames in enumerate(components):
        comp_of[frames] = c
    solved_mask = np.zeros(len(ms), bool)
    final_norm = np.zeros(len(ms))
    for c, frames in enumerate(components):
        if len(frames) < min_frames:
            if len(frames) > 1:
                skipped.append(frames)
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
        a, it, r_fin = _solve_component(sub, frames, formulation, huber_k=huber_k, sigma=sig,
                                        prior_sigma=prior_sigma,
                                        anchor=None if anchor is None else int(anchor),
                                        anchor_sigma=anchor_sigma, max_iterations=max_iterations,
                                        reject_outliers=reject_outliers, translation_sigma=tsig,
                                        mean_anchor=mean_anchor)
        final_norm[sel] = _norms(r_fin)
        iterations += it
        scales[frames] = np.exp(a)
        optimized[frames] = True
        solved_mask |= sel

    if not optimized.any():
        return empty(f"no connected component with >= {min_frames} frames (components {components}): "
                     "scales kept at 1")
    used = ms if solved_mask.all() else ms.take(solved_mask)
    a_all = np.log(scales)
    r0, _, _ = _residuals(used, np.zeros(n), formulation, jacobians=False)
    r1, _, _ = _residuals(used, a_all, formulation, jacobians=False)
    w0, _, _ = _residuals(used, np.zeros(n), "world3d", jacobians=False)
    w1, _, _ = _residuals(used, a_all, "world3d", jacobians=False)
    n1 = _norms(r1)
    lonely = [f for f in range(n) if not optimized[f]]
    reason = "ok" if not lonely else (
        f"frames {lonely} kept at s = 1 (components with < {min_frames} frames or no usable pair: "
        f"{[g for g in components if not optimized[g[0]]]})")
    return FrameScaleResult(
        scales=scales, optimized=optimized, reason=reason, iterations=iterations, n_matches=len(used),
        n_inliers=int(np.sum(final_norm[solved_mask] <= huber_k)),
        residual_before=_stats(_norms(r0), _norms(w0), units),
        residual_after=_stats(n1, _norms(w1), units),
        components=components, formulation=formulation,
        diagnostics={"pair_matches": counts.tolist(), "skipped_components": skipped, "sigma": sig,
                     "translation_sigma": translation_sigma},
    )
