"""Submap-level scale optimization (ScaRF method step 8): one log-scale per submap, SLAM poses fixed.

A submap ``k`` maps its anchor-frame points ``p`` to the world as ``t_k + s_k R_k p``. Correspondences
between submaps (the same pixel of a shared overlap frame, or verified loop-closure matches) give
residuals between the two world points; we solve for ``a_k = log s_k`` with GTSAM, one vectorized
``CustomFactor`` per link (all of the link's residuals computed in numpy, per-correspondence Huber via
IRLS weights recomputed at every linearization; no Python callback per residual).

Two residual formulations (``formulation``):

- ``"world"``: ``r = (t_a + s_a R_a p_a) - (t_b + s_b R_b p_b)`` in metres (the paper's). With equal
  scales this is ``(1 - s) Δt + s n`` (Δt the anchor baseline, n the point noise): noise comparable to
  the baseline biases the solution toward shrinking scales (method.md's pitfall).
- ``"relative"`` (default): the same vector divided by the current range of the correspondence
  ``ρ = (s_a |p_a| + s_b |p_b|) / 2`` and multiplied by the link's median initial range ``ρ̄`` (so that
  ``huber_k`` stays in metres). Shrinking all scales now *raises* the cost (``Δt / (s ρ)`` grows), and
  the estimate of ``1 / s`` is unbiased under zero-mean point noise. Measured on noisy synthetic
  submaps (tests and ``bench.global_bench``) it keeps the absolute scale where ``"world"`` shrinks it.

The metric SLAM translations make the absolute scale observable (``r`` changes with a common scale
through ``Δt``); one anchor prior per connected component (``anchor_sigma`` on its log-scale around its
current value) removes what is left of the gauge freedom; weak priors (``prior_sigma``) pull every scale
toward 1. In a window, submaps outside the window are held fixed and anchor it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

from scarf_service.engine.config import MapConfig
from scarf_service.engine.robust_scale import (
    LastValueMemo,
    NormalEquations,
    compressed_factor,
    connected_components,
    huber_sqrt_weights,
    levenberg_marquardt,
)
from scarf_service.engine.submap_gate import MAX_MOVE_SIGMAS, RISE_Z, TransferCost
from scarf_service.engine.types import Submap
from scarf_service.errors import InvalidInputError

Formulation = Literal["world", "relative"]
WindowKind = Literal["latest3", "latest10", "all"]

#: Pixel count below which an overlap gives no link.
MIN_LINK_POINTS = 10
#: Noise of one correspondence (m): whitens the data residuals against the priors.
POINT_SIGMA = 0.05
#: Largest factor by which one solve may change a scale before it is rejected as a failure.
MAX_SCALE_CHANGE = 2.0
#: Every this many submaps the latest-10 window runs instead of the latest-3 one.
LONG_WINDOW_EVERY = 5
#: Levenberg-Marquardt stops when the cost (whitened, unitless) drops by less than this fraction, or this much.
RELATIVE_COST_TOL = 1e-10
ABSOLUTE_COST_TOL = 1e-12
#: ``prior_huber_where="agree"``: links agree about a submap's scale when every two of them imply log-scales within
#: this many standard errors (their sigmas, added in quadrature) of each other.
AGREE_Z = 2.0
#: Relative ridge on a link's J^T J (its trace times this on the diagonal): keeps its Cholesky factor defined.
LINK_RIDGE = 1e-12


@dataclass
class SubmapLink:
    """Correspondences between submaps ``a`` and ``b``.

    p_a, p_b: (M, 3) float32 points in each submap's anchor frame (unscaled, metres before scale).
    kind: "overlap" (shared keyframe) or "loop" (verified loop-closure matches).
    weight: multiplies the link's information (1 = as many points as it has).
    sigma: the most this link counts for, as a measurement of the log-scale ratio of its submaps (None: the
    solver's ``link_sigma``): ``overlap_link`` sets it from how well the shared frame's scale was solved.
    """

    a: str
    b: str
    p_a: np.ndarray
    p_b: np.ndarray
    kind: str = "overlap"
    weight: float = 1.0
    info: dict = field(default_factory=dict)
    sigma: float | None = None

    def __post_init__(self) -> None:
        self.p_a = np.asarray(self.p_a, np.float32)
        self.p_b = np.asarray(self.p_b, np.float32)
        if self.p_a.ndim != 2 or self.p_a.shape[1] != 3 or self.p_a.shape != self.p_b.shape:
            raise InvalidInputError(
                f"SubmapLink {self.a}->{self.b}: p_a and p_b must both be (M, 3), got {self.p_a.shape} "
                f"and {self.p_b.shape}")
        if self.a == self.b:
            raise InvalidInputError(f"SubmapLink links submap {self.a!r} to itself")
        if not (np.isfinite(self.weight) and self.weight > 0):
            raise InvalidInputError(f"SubmapLink weight must be finite and > 0, got {self.weight}")
        if self.sigma is not None and not (np.isfinite(self.sigma) and self.sigma > 0):
            raise InvalidInputError(f"SubmapLink sigma must be finite and > 0, got {self.sigma}")

    def __len__(self) -> int:
        return len(self.p_a)

    @property
    def key(self) -> str:
        return f"{self.a}->{self.b}"


@dataclass
class SubmapScaleResult:
    """Solved submap scales. ``scales`` holds every input id (unchanged where not optimized).

    residual_before / residual_after: link key "a->b" -> median world-point distance (m) of its
    correspondences at the initial / solved scales. reason: "ok" or why something was left alone.
    """

    scales: dict[str, float]
    iterations: int
    optimized: list[str]
    fixed: list[str]
    residual_before: dict[str, float]
    residual_after: dict[str, float]
    reason: str


def frame_solved(sub: Submap, index: int) -> bool:
    """Whether frame ``index`` of ``sub`` got its scale from frame-scale optimization (its diagnostics say so)."""
    fo = sub.diagnostics.get("frame_opt") if isinstance(sub.diagnostics, dict) else None
    solved = (fo or {}).get("solved")
    return bool(solved[index]) if isinstance(solved, list) and index < len(solved) else False


def overlap_link(sub_a: Submap, sub_b: Submap, *, max_points: int = 1000, seed: int = 0,
                 solved_sigma: float | None = None, unsolved_sigma: float | None = None) -> SubmapLink | None:
    """Correspondences between two submaps from their shared keyframe(s): the same pixel of a shared
    frame maps, through each submap's ``pixel_index`` row, to one point in each submap.

    At most ``max_points`` pixels are kept (uniform random subsample, deterministic in ``seed``).
    Returns None when the submaps share no keyframe or fewer than ``MIN_LINK_POINTS`` pixels hold a
    point in both. With ``solved_sigma`` and ``unsolved_sigma`` (log-scale), the link's ``sigma`` is
    ``sqrt(q_a^2 + q_b^2)`` with q the uncertainty of the shared frame's scale in each submap: solved by
    frame-scale optimization or not (then it carries the depth source's own per-frame error).
    """
    if max_points < 1:
        raise InvalidInputError(f"max_points must be >= 1, got {max_points}")
    shared = [k for k in sub_a.keyframe_ids if k in set(sub_b.keyframe_ids)]
    if not shared:
        return None
    idx_a_all: list[np.ndarray] = []
    idx_b_all: list[np.ndarray] = []
    for kf in shared:  # one or two shared frames: a loop over frames, vectorized over pixels
        ia = sub_a.keyframe_ids.index(kf)
        ib = sub_b.keyframe_ids.index(kf)
        pa = np.asarray(sub_a.pixel_index[ia])
        pb = np.asarray(sub_b.pixel_index[ib])
        if pa.shape != pb.shape:
            raise InvalidInputError(
                f"pixel_index of shared keyframe {kf!r} differs in shape: {pa.shape} in {sub_a.submap_id}, "
                f"{pb.shape} in {sub_b.submap_id}")
        pa = pa.ravel()
        pb = pb.ravel()
        ok = (pa >= 0) & (pb >= 0)
        idx_a_all.append(pa[ok])
        idx_b_all.append(pb[ok])
    idx_a = np.concatenate(idx_a_all)
    idx_b = np.concatenate(idx_b_all)
    if len(idx_a) < MIN_LINK_POINTS:
        return None
    if len(idx_a) > max_points:
        sel = np.random.default_rng(seed).choice(len(idx_a), size=max_points, replace=False)
        sel.sort()
        idx_a = idx_a[sel]
        idx_b = idx_b[sel]
    sigma = None
    if solved_sigma is not None and unsolved_sigma is not None:
        kf = shared[0]
        q = [solved_sigma if frame_solved(sm, sm.keyframe_ids.index(kf)) else unsolved_sigma
             for sm in (sub_a, sub_b)]
        sigma = float(np.hypot(q[0], q[1]))
    return SubmapLink(sub_a.submap_id, sub_b.submap_id, sub_a.points[idx_a], sub_b.points[idx_b],
                      kind="overlap", info={"shared_keyframes": shared}, sigma=sigma)


#: Depth sources whose scale comes from the SLAM poses themselves (plane sweep on the poses): their submaps
#: have no scale error of their own to correct, so submap opt holds them (measured on held-out scenes: per-submap
#: precision 0.47-0.82 at S = 1, 0.02-0.64 at the solved S).
POSE_SCALED_SOURCES: frozenset[str] = frozenset({"mvs"})


def submap_priors(subs: Mapping[str, Submap], config: MapConfig) -> dict[str, float | None] | None:
    """Per submap, the prior sigma of its own absolute scale for ``optimize_submap_scales(prior_sigmas=...)``:
    None (held) for pose-scaled depth (``POSE_SCALED_SOURCES``, from the submap's diagnostics), else
    ``config.submap_prior_sigma``. Returns None when the config asks for the paper's weak prior."""
    if config.submap_prior_sigma is None:
        return None
    return {sid: None if sm.diagnostics.get("depth_source") in POSE_SCALED_SOURCES else config.submap_prior_sigma
            for sid, sm in subs.items()}


def window_ids(ordered_ids: Sequence[str], kind: WindowKind) -> list[str]:
    """The submap ids free to move in a window: the latest 3, the latest 10, or all (creation order)."""
    ids = list(ordered_ids)
    if kind == "all":
        return ids
    if kind == "latest3":
        return ids[-3:]
    if kind == "latest10":
        return ids[-10:]
    raise InvalidInputError(f"unknown window kind {kind!r} (latest3, latest10, all)")


def schedule_window(n_submaps: int) -> Literal["latest3", "latest10"]:
    """Window to run after the ``n_submaps``-th submap was added: latest 10 every 5 submaps, else latest 3.

    (After a trajectory update and at the end of a session the caller runs "all".)
    """
    if n_submaps < 1:
        raise InvalidInputError(f"n_submaps must be >= 1, got {n_submaps}")
    return "latest10" if n_submaps % LONG_WINDOW_EVERY == 0 else "latest3"


def fresh_start(scales: Mapping[str, float], window: Sequence[str],
                prior_sigmas: Mapping[str, float | None] | None = None) -> dict[str, float]:
    """Start scales for solving ``window`` afresh: its free submaps at s = 1 (where the priors pull, and the reference
    of ``accept_gate``), the others (outside the window, or held by a None in ``prior_sigmas``) at their current
    scale. Solved from these, a window's result depends on the scales outside it only, not on the moves earlier
    windows made inside it: the "all" window gives the one batch solve whatever windows ran before (so the final map
    does not depend on the order in which submaps finished). scales: submap id -> current scale (> 0)."""
    held = {sid for sid, sg in (prior_sigmas or {}).items() if sg is None}
    inside = set(window) - held
    return {sid: 1.0 if sid in inside else float(v) for sid, v in scales.items()}


@dataclass
class _LinkData:
    """A link's correspondences rotated into the world, (3, M) layout: r = c + s_a A - s_b B."""

    link: SubmapLink
    A: np.ndarray  # (3, M) float64 R_a p_a
    B: np.ndarray  # (3, M) float64 R_b p_b
    c: np.ndarray  # (3, 1) t_a - t_b
    nA: np.ndarray  # (M,) |p_a|
    nB: np.ndarray  # (M,) |p_b|
    rho_bar: float  # median range at the initial scales (m)

    def residual(self, s_a: float, s_b: float, formulation: Formulation, jac: bool = True
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """-> residuals (3, M) and (if ``jac``) their derivatives (3, M) wrt log s_a and log s_b."""
        sA = s_a * self.A
        sB = s_b * self.B
        u = sA - sB
        u += self.c
        if formulation == "world":
            return (u, sA, -sB) if jac else (u, None, None)
        ha = (0.5 * s_a) * self.nA
        hb = (0.5 * s_b) * self.nB
        inv_rho = np.maximum(ha + hb, 1e-9)
        np.divide(1.0, inv_rho, out=inv_rho)
        f = self.rho_bar * inv_rho
        r = np.multiply(u, f, out=u)
        if not jac:
            return r, None, None
        # dr_a = sA f - r (ha / rho), dr_b = -sB f - r (hb / rho), in place
        sA *= f
        ha *= inv_rho
        sA -= r * ha
        np.negative(f, out=f)
        sB *= f
        hb *= inv_rho
        sB -= r * hb
        return r, sA, sB

    def distance(self, s_a: float, s_b: float) -> float:
        """Median world-point distance (m) of the correspondences at scales (s_a, s_b)."""
        u = self.c + s_a * self.A - s_b * self.B
        return _median(np.sqrt(np.einsum("ij,ij->j", u, u)))


def link_data(ln: SubmapLink, poses: Mapping[str, np.ndarray], scales: Mapping[str, float]) -> _LinkData:
    """A link's correspondences rotated into the world with the submaps' poses (id -> ``T_world_anchor`` (4, 4)),
    its median range taken at ``scales`` (id -> scale)."""
    Ta = np.asarray(poses[ln.a], np.float64)
    Tb = np.asarray(poses[ln.b], np.float64)
    A = Ta[:3, :3] @ ln.p_a.T.astype(np.float64)
    B = Tb[:3, :3] @ ln.p_b.T.astype(np.float64)
    nA = _row_norms(ln.p_a).astype(np.float64)
    nB = _row_norms(ln.p_b).astype(np.float64)
    rho0 = 0.5 * (scales[ln.a] * nA + scales[ln.b] * nB)
    c = (Ta[:3, 3] - Tb[:3, 3])[:, None]
    return _LinkData(ln, A, B, c, nA, nB, max(_median(rho0), 1e-6))


def _row_norms(p: np.ndarray) -> np.ndarray:
    """Euclidean norms (M,) of the rows of p (M, 3), in p's dtype: ``np.linalg.norm(p, axis=1)``
    (same sums, same order) without its per-call overhead."""
    sq = p * p
    return np.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2])


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array (NaN if it holds one), by one SIMD sort: a fraction of
    ``np.median``'s per-call overhead on the small arrays (~1000) of a link."""
    n = len(x)
    if n == 0:
        return float(np.median(x))
    srt = np.sort(x)
    if np.isnan(srt[-1]):  # NaNs sort last
        return float("nan")
    h = n // 2
    return float(srt[h]) if n % 2 else float((srt[h - 1] + srt[h]) / 2)


def optimize_submap_scales(poses: Mapping[str, np.ndarray], scales: Mapping[str, float],
                           links: Sequence[SubmapLink], *, window: Sequence[str] | None = None,
                           huber_k: float = 0.1, prior_sigma: float = 1.0, anchor_sigma: float = 0.05,
                           anchor: str | None = None, formulation: Formulation = "relative",
                           point_sigma: float = POINT_SIGMA, max_iterations: int = 50,
                           max_scale_change: float = MAX_SCALE_CHANGE,
                           link_sigma: float | None = None,
                           prior_sigmas: Mapping[str, float | None] | None = None,
                           accept_gate: bool = False,
                           metric_cost: Callable[[str], TransferCost | None] | None = None,
                           metric_z: float = RISE_Z,
                           metric_max_move: float | None = MAX_MOVE_SIGMAS,
                           prior_huber: float | None = None,
                           prior_huber_where: Literal["all", "agree"] = "all") -> SubmapScaleResult:
    """Solve one scale per submap from inter-submap correspondences; poses stay fixed.

    poses: submap id -> current ``T_world_anchor`` (4, 4). scales: submap id -> current scale (> 0),
    the initial values. links: correspondences (overlap and loop). window: ids free to move (None: all
    ids that appear in a link); linked submaps outside it are held fixed at their current scale.
    huber_k: robust kernel width (m) on each correspondence's residual norm. prior_sigma: weak prior
    on every free log-scale toward 0 (s = 1). anchor_sigma: prior on one free submap's log-scale
    around its current value, per connected component of free submaps not tied to a fixed one;
    ``anchor`` picks it (else the component's first id in ``window``/link order). point_sigma: noise of
    one correspondence (m). max_scale_change: a solution that changes any scale by more than this
    factor (or is not finite) is rejected and the scales are kept (``reason`` says so): a collapsed
    map is worse than an unrefined one. link_sigma: at most this much is one link worth, as a measurement
    of the log-scale of one submap against the other (None: as many independent points as it has). Its
    points are not independent: an overlap link ties the submaps through one shared frame whose scale
    each submap estimated with an error of a few percent, and a thousand points do not average that out;
    a link's own ``sigma`` overrides it.
    prior_sigmas: per submap id, the uncertainty (log-scale) of its own absolute scale, as a prior toward
    s = 1 (the depth source's metric scale); None for a submap means its scale is not to be corrected (held
    at its current value: pose-scaled MVS depth). When given, these priors fix the gauge (no anchor prior)
    and replace ``prior_sigma`` for the ids they name.
    accept_gate: keep a submap's new scale only where it lowers the summed median residual (m) of that
    submap's links (the metric constraints: SLAM poses and correspondences); elsewhere the old scale stays.
    metric_cost: submap id -> the ``engine.submap_gate.TransferCost`` of its own frames (None: no verdict), asked
    only for submaps whose scale the solve changed. A submap whose own pose-anchored transfers are worse at its
    new scale by more than ``metric_z`` standard errors is held at its old scale and the others are solved again
    (until none is refused): the links alone cannot tell a right submap pulled toward a wrong neighbour from a
    wrong one corrected. Only moves smaller than ``metric_max_move`` times the submap's solve uncertainty
    (``(1 / prior^2 + sum over its links of 1 / sigma^2)^-1/2``, log-scale) are checked (None: every move).
    prior_huber: the priors toward s = 1 (``prior_sigma`` / ``prior_sigmas``) as Huber losses with this width in
    sigmas (None: Gaussian): a submap off by more than its prior expects is then corrected by its links.
    prior_huber_where: "all" (every free submap's prior) or "agree" (``huber_release``: only the priors of the
    submaps that the Gaussian solve leaves beyond ``prior_huber`` sigmas and whose links agree among themselves
    about their scale; the others stay Gaussian).
    Returns a ``SubmapScaleResult``.
    """
    if not max_scale_change > 1:
        raise InvalidInputError(f"max_scale_change must be > 1, got {max_scale_change}")
    for name, v in (("huber_k", huber_k), ("prior_sigma", prior_sigma), ("anchor_sigma", anchor_sigma),
                    ("point_sigma", point_sigma), ("link_sigma", 1.0 if link_sigma is None else link_sigma)):
        if not (np.isfinite(v) and v > 0):
            raise InvalidInputError(f"{name} must be finite and > 0, got {v}")
    if formulation not in ("world", "relative"):
        raise InvalidInputError(f"formulation must be 'world' or 'relative', got {formulation!r}")
    if prior_huber_where not in ("all", "agree"):
        raise InvalidInputError(f"prior_huber_where must be 'all' or 'agree', got {prior_huber_where!r}")
    out_scales = {k: float(v) for k, v in scales.items()}
    vals = np.fromiter(out_scales.values(), np.float64, len(out_scales))
    if not np.all(np.isfinite(vals) & (vals > 0)):  # one vectorized check; name the first bad one
        k, v = next((k, v) for k, v in out_scales.items() if not (np.isfinite(v) and v > 0))
        raise InvalidInputError(f"scale of submap {k!r} must be finite and > 0, got {v}")

    linked: dict[str, None] = {}  # ids in link order (a dict: ordered, O(1) membership)
    for ln in links:
        for sid in (ln.a, ln.b):
            if sid not in linked:
                if sid not in poses or sid not in out_scales:
                    raise InvalidInputError(f"link {ln.key} names submap {sid!r}, which has no pose or scale")
                linked[sid] = None
    link_ids = list(linked)
    free_order = list(window) if window is not None else link_ids
    held = {sid for sid, sg in (prior_sigmas or {}).items() if sg is None}
    free = [sid for sid in free_order if sid in linked and sid not in held]
    unlinked = [sid for sid in free_order if sid not in linked]
    free_set = set(free)
    used = [ln for ln in links if (ln.a in free_set or ln.b in free_set) and len(ln) > 0]
    fixed = sorted({sid for ln in used for sid in (ln.a, ln.b) if sid not in free_set})
    if not used:
        return SubmapScaleResult(out_scales, 0, [], fixed, {}, {}, "no links touch the window: scales kept")

    data = [link_data(ln, poses, out_scales) for ln in used]

    keys = _link_keys([d.link for d in data])
    residual_before = {k: d.distance(out_scales[d.link.a], out_scales[d.link.b])
                       for k, d in zip(keys, data, strict=True)}

    key_of = {sid: i for i, sid in enumerate(free)}
    values = gtsam.Values()
    for sid in free:
        values.insert(key_of[sid], np.array([np.log(out_scales[sid])]))
    graph = gtsam.NonlinearFactorGraph()
    for d in data:
        graph.add(_link_factor(d, key_of, out_scales, huber_k, point_sigma, formulation,
                               d.link.sigma if d.link.sigma is not None else link_sigma))
    prior_noise = gtsam.noiseModel.Isotropic.Sigma(1, prior_sigma)
    own_prior = {sid: sg for sid, sg in (prior_sigmas or {}).items() if sg is not None}
    heavy: set[str] | None = None  # the ids whose prior is heavy-tailed (None: all, when prior_huber is set)
    if prior_huber is not None and prior_huber_where == "agree":
        gauss = optimize_submap_scales(
            poses, scales, links, window=window, huber_k=huber_k, prior_sigma=prior_sigma, anchor_sigma=anchor_sigma,
            anchor=anchor, formulation=formulation, point_sigma=point_sigma, max_iterations=max_iterations,
            max_scale_change=max_scale_change, link_sigma=link_sigma, prior_sigmas=prior_sigmas)
        sig = {sid: own_prior.get(sid, prior_sigma) for sid in free}
        heavy = huber_release(data, {**out_scales, **gauss.scales}, sig, prior_huber, formulation, huber_k,
                              link_sigma)
    for sid in free:
        noise: gtsam.noiseModel.Base = (gtsam.noiseModel.Isotropic.Sigma(1, own_prior[sid]) if sid in own_prior
                                        else prior_noise)
        if prior_huber is not None and (heavy is None or sid in heavy):
            # a heavy-tailed prior: beyond prior_huber sigmas its pull stops growing
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(prior_huber), noise)
        graph.add(gtsam.PriorFactorVector(key_of[sid], np.zeros(1), noise))

    # One anchor per component of free submaps that no fixed submap ties down.
    edges = [(d.link.a, d.link.b) for d in data if d.link.a in free_set and d.link.b in free_set]
    tied = ({d.link.a for d in data if d.link.b not in free_set}
            | {d.link.b for d in data if d.link.a not in free_set})
    anchors: list[str] = []
    for comp in connected_components(free, edges):
        if tied.intersection(comp) or own_prior.keys() >= set(comp):
            continue
        pick = anchor if anchor in comp else comp[0]
        anchors.append(pick)
        graph.add(gtsam.PriorFactorVector(key_of[pick], np.array([np.log(out_scales[pick])]),
                                          gtsam.noiseModel.Isotropic.Sigma(1, anchor_sigma)))

    result, iterations = levenberg_marquardt(graph, values, max_iterations=max_iterations,
                                             relative_tol=RELATIVE_COST_TOL, absolute_tol=ABSOLUTE_COST_TOL)
    solved = {sid: float(np.exp(result.atVector(key_of[sid])[0])) for sid in free}
    ratio = np.array([solved[sid] / out_scales[sid] for sid in free])
    notes = [f"anchored: {', '.join(anchors)}"] if anchors else []
    if heavy:
        notes.append(f"heavy-tailed prior (links agree): {', '.join(sorted(heavy))}")
    if unlinked:
        notes.append(f"no links, kept: {', '.join(unlinked)}")
    bad = ~np.isfinite(ratio) | (ratio > max_scale_change) | (ratio < 1 / max_scale_change)
    if bad.any():
        worst = free[int(np.flatnonzero(bad)[0])]
        reason = (f"rejected: the solution changes the scale of {worst} by a factor "
                  f"{solved[worst] / out_scales[worst]:.3g} (limit {max_scale_change:g}); scales kept")
        return SubmapScaleResult(out_scales, iterations, [], fixed, residual_before,
                                 dict(residual_before), reason)
    if metric_cost is not None:
        limit = None
        if metric_max_move is not None:
            info = {sid: 1.0 / own_prior.get(sid, prior_sigma) ** 2 for sid in free}
            for d in data:
                lsg = d.link.sigma if d.link.sigma is not None else link_sigma
                for sid in (d.link.a, d.link.b):
                    if sid in info:
                        info[sid] += np.inf if lsg is None else 1.0 / lsg**2
            limit = {sid: metric_max_move / np.sqrt(v) for sid, v in info.items()}
        refused = _metric_refusals(metric_cost, free, out_scales, solved, metric_z, limit)
        if refused:
            held_prior: dict[str, float | None] = {**(prior_sigmas or {}), **dict.fromkeys(refused)}
            again = optimize_submap_scales(
                poses, scales, links, window=window, huber_k=huber_k, prior_sigma=prior_sigma,
                anchor_sigma=anchor_sigma, anchor=anchor, formulation=formulation, point_sigma=point_sigma,
                max_iterations=max_iterations, max_scale_change=max_scale_change, link_sigma=link_sigma,
                prior_sigmas=held_prior, accept_gate=accept_gate, metric_cost=metric_cost, metric_z=metric_z,
                metric_max_move=metric_max_move, prior_huber=prior_huber, prior_huber_where=prior_huber_where)
            note = f"held (own transfers worse at the new scale): {', '.join(refused)}"
            again.reason = f"{again.reason[:-1]}; {note})" if again.reason.endswith(")") else f"{again.reason} ({note})"
            return again
    if accept_gate:
        solved, kept = _gate_by_residual(data, out_scales, solved)
        if kept:
            notes.append(f"kept (no lower link residual): {', '.join(kept)}")
    out_scales.update(solved)
    residual_after = {k: d.distance(out_scales[d.link.a], out_scales[d.link.b])
                      for k, d in zip(keys, data, strict=True)}
    reason = "ok" + (f" ({'; '.join(notes)})" if notes else "")
    return SubmapScaleResult(out_scales, iterations, free, fixed, residual_before,
                             residual_after, reason)


def link_log_ratio(d: _LinkData, s_a: float, s_b: float, formulation: Formulation, huber_k: float,
                   iterations: int = 20) -> float:
    """What one link alone says about its submaps: the ``log(s_b / s_a)`` that minimizes its own (Huber-weighted)
    residual with ``s_a`` held, by Gauss-Newton on ``log s_b`` from ``s_b``."""
    x = float(np.log(s_b))
    for _ in range(iterations):
        r, _, dr_b = d.residual(s_a, float(np.exp(x)), formulation, jac=True)
        w = huber_sqrt_weights(np.sqrt(np.einsum("ij,ij->j", r, r)), huber_k)
        e = (r * w).reshape(-1)
        J = (dr_b * w).reshape(-1) if dr_b is not None else np.zeros_like(e)
        jj = float(J @ J)
        if not jj > 0:
            break
        step = -float(J @ e) / jj
        x += step
        if abs(step) < 1e-8:
            break
    return x - float(np.log(s_a))


def _agree(values: Sequence[float], sigmas: Sequence[float], z: float) -> bool:
    """Whether every two of ``values`` (log-scales, >= 2 of them) lie within ``z`` times their sigmas (in
    quadrature) of each other."""
    v = np.asarray(values, np.float64)
    sg = np.asarray(sigmas, np.float64)
    gap = np.abs(v[:, None] - v[None, :])
    return bool(np.all(gap <= z * np.hypot(sg[:, None], sg[None, :])))


def huber_release(data: Sequence[_LinkData], solved: Mapping[str, float], sigmas: Mapping[str, float],
                  width: float, formulation: Formulation, huber_k: float, link_sigma: float | None,
                  z: float = AGREE_Z) -> set[str]:
    """The free submaps (the keys of ``sigmas``: id -> prior sigma, log-scale) whose prior may be heavy-tailed:
    the Gaussian solution ``solved`` (id -> scale) leaves them beyond ``width`` prior sigmas, and their links agree
    among themselves about their scale. Each link implies a log-scale for the submap (its other submap's solved
    log-scale plus what the link alone says, ``link_log_ratio``); with two or more links the implied values must
    lie within ``z`` standard errors (the links' sigmas) of each other. A single link (a chain's end) cannot be
    checked against another: it counts only where its other submap's position is confirmed (that submap's prior
    and its other links agree about it). Links without a sigma (None: one per correspondence) count ``link_sigma``
    or, without it, 0.01."""
    default = link_sigma if link_sigma is not None else 0.01
    implied: dict[str, list[tuple[float, float, str]]] = {}  # id -> (implied log-scale, sigma, other id)
    for d in data:
        a, b = d.link.a, d.link.b
        delta = link_log_ratio(d, solved[a], solved[b], formulation, huber_k)
        sg = d.link.sigma if d.link.sigma is not None else default
        implied.setdefault(b, []).append((float(np.log(solved[a])) + delta, sg, a))
        implied.setdefault(a, []).append((float(np.log(solved[b])) - delta, sg, b))

    def confirmed(nb: str, sid: str) -> bool:
        """The neighbour's own prior (toward s = 1, where it has one) and its links other than the one to ``sid``
        agree about its scale."""
        vals = [(v, sg) for v, sg, other in implied.get(nb, []) if other != sid]
        if nb in sigmas:
            vals.append((0.0, sigmas[nb]))
        return len(vals) >= 2 and _agree([v[0] for v in vals], [v[1] for v in vals], z)

    out = set()
    for sid, sg in sigmas.items():
        mine = implied.get(sid, [])
        if abs(np.log(solved[sid])) <= width * sg or not mine:
            continue
        if (len(mine) >= 2 and _agree([m[0] for m in mine], [m[1] for m in mine], z)) or (
                len(mine) == 1 and confirmed(mine[0][2], sid)):
            out.add(sid)
    return out


def _metric_refusals(metric_cost: Callable[[str], TransferCost | None], free: Sequence[str],
                     old: Mapping[str, float], new: Mapping[str, float], z: float,
                     limit: Mapping[str, float] | None = None) -> list[str]:
    """The free submaps whose own ``TransferCost`` rises significantly (``z`` standard errors) from the old to
    the new scale; a submap whose scale moved by less than 1e-4 (log), or by more than its ``limit`` (log), is
    not asked."""
    out = []
    for sid in free:
        move = abs(np.log(new[sid] / old[sid]))
        if move < 1e-4 or (limit is not None and move > limit[sid]):
            continue
        cost = metric_cost(sid)
        if cost is not None and cost.significant_rise(old[sid], new[sid], z)[0]:
            out.append(sid)
    return out


def _gate_by_residual(data: Sequence[_LinkData], old: Mapping[str, float], new: Mapping[str, float]
                      ) -> tuple[dict[str, float], list[str]]:
    """Per submap (in order), keep the new scale only where the summed median distance (m) of its links is
    lower with it than with its old scale (the others at their current choice). -> (scales, ids kept old)."""
    cur = {**old, **new}
    kept = []
    for sid in new:
        mine = [d for d in data if sid in (d.link.a, d.link.b)]

        def cost(v: float, mine: list[_LinkData] = mine, sid: str = sid) -> float:
            sc = {**cur, sid: v}
            return sum(d.distance(sc[d.link.a], sc[d.link.b]) for d in mine)

        if cost(new[sid]) >= cost(old[sid]):
            cur[sid] = old[sid]
            kept.append(sid)
    return {sid: cur[sid] for sid in new}, kept


def _link_keys(links: Sequence[SubmapLink]) -> list[str]:
    """Report keys of links: "a->b", "a->b (loop)" for loop links, "#2", "#3" ... on repeats."""
    seen: dict[str, int] = {}
    out = []
    for ln in links:
        k = ln.key if ln.kind == "overlap" else f"{ln.key} ({ln.kind})"
        seen[k] = seen.get(k, 0) + 1
        out.append(k if seen[k] == 1 else f"{k} #{seen[k]}")
    return out


def _link_factor(d: _LinkData, key_of: Mapping[str, int], scales: Mapping[str, float], huber_k: float,
                 point_sigma: float, formulation: Formulation, link_sigma: float | None = None
                 ) -> gtsam.CustomFactor:
    """One GTSAM factor for all of a link's residuals, Huber-reweighted at each evaluation.

    The link's whitened residual ``e`` (3M,) with Jacobian ``J`` (3M, k) (k = 1 or 2 free log-scales) is
    handed to GTSAM compressed to k + 1 rows (``robust_scale.compressed_factor``, with a relative 1e-12
    ridge on ``J^T J``): same cost, gradient and Gauss-Newton Hessian as the 3M rows, so the optimization
    is unchanged while GTSAM eliminates k + 1 rows instead of 3M.

    Per-evaluation cost: GTSAM's Levenberg-Marquardt evaluates the error at new values and then, once
    the step is accepted, linearizes at those same values. Every evaluation therefore computes the
    weighted residual and Jacobian together, memoized for the next call at the same values.
    """
    a, b = d.link.a, d.link.b
    free_a = a in key_of
    free_b = b in key_of
    keys = [key_of[s] for s in (a, b) if s in key_of]
    s_a_fixed = scales[a]
    s_b_fixed = scales[b]
    gain = np.sqrt(d.link.weight) / point_sigma
    if link_sigma is not None:  # cap the link's information on the log-scale at 1 / link_sigma^2
        _, dr_a, _ = d.residual(scales[a], scales[b], formulation, jac=True)
        info = float(np.sum((gain * dr_a) ** 2))
        if info > 1.0 / link_sigma**2:
            gain = gain / (link_sigma * np.sqrt(info))

    def read(v: gtsam.Values) -> np.ndarray:
        return np.array([v.atVector(key)[0] for key in keys])

    def normal_equations(x: np.ndarray) -> NormalEquations:
        """|e|^2, J^T e (k,), J^T J (k, k) of the whitened rows at the free log-scales ``x`` (k,)."""
        s_a = float(np.exp(x[0])) if free_a else s_a_fixed
        s_b = float(np.exp(x[-1])) if free_b else s_b_fixed
        r, dr_a, dr_b = d.residual(s_a, s_b, formulation, jac=True)
        w = gain * huber_sqrt_weights(np.sqrt(np.einsum("ij,ij->j", r, r)), huber_k)
        e = r * w
        e = e.reshape(-1)
        J = [(c * w).reshape(-1) for c, f in ((dr_a, free_a), (dr_b, free_b)) if f and c is not None]
        ee = float(e @ e)
        g00 = float(J[0] @ J[0])
        b0 = float(J[0] @ e)
        if len(J) == 2:
            g01 = float(J[0] @ J[1])
            return ee, (b0, float(J[1] @ e)), ((g00, g01), (g01, float(J[1] @ J[1])))
        return ee, (b0,), ((g00,),)

    linearize = LastValueMemo(normal_equations)
    return compressed_factor(keys, read, lambda x: linearize(x)[0], linearize, ridge=LINK_RIDGE)
