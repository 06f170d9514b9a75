"""Submap-level scale optimization on exact synthetic submaps of the analytic room."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from scarf_service.bench.global_bench import analytic_submaps
from scarf_service.engine.submap_scale import (
    SubmapLink,
    fresh_start,
    huber_release,
    link_data,
    link_log_ratio,
    optimize_submap_scales,
    overlap_link,
    schedule_window,
    window_ids,
)
from scarf_service.errors import InvalidInputError

N_SUB = 6
ERRS = np.random.default_rng(7).uniform(0.9, 1.1, N_SUB)


@pytest.fixture(scope="module")
def exact() -> tuple[list, object]:
    return analytic_submaps(N_SUB, scale_errors=ERRS)


@pytest.fixture(scope="module")
def noisy() -> tuple[list, object]:
    return analytic_submaps(N_SUB, scale_errors=ERRS, depth_noise=0.03, seed=3)


def _problem(subs: list) -> tuple[dict, dict, list[SubmapLink]]:
    links = [overlap_link(a, b) for a, b in itertools.pairwise(subs)]
    assert all(ln is not None for ln in links)
    return ({s.submap_id: s.T_world_anchor for s in subs}, {s.submap_id: 1.0 for s in subs}, links)


def test_overlap_link_same_pixel_same_world_point(exact: tuple) -> None:
    subs, _ = exact
    a, b = subs[1], subs[2]
    ln = overlap_link(a, b, max_points=500, seed=1)
    assert ln is not None and len(ln) == 500 and ln.kind == "overlap"
    assert ln.info["shared_keyframes"] == [a.keyframe_ids[-1]] == [b.keyframe_ids[0]]
    # With the true scales (1 / error) both ends of every correspondence are the same world point.
    wa = a.world_points(scale=1 / ERRS[1])
    wb = b.world_points(scale=1 / ERRS[2])
    wa_l = ln.p_a @ (a.T_world_anchor[:3, :3].T / ERRS[1]) + a.T_world_anchor[:3, 3]
    wb_l = ln.p_b @ (b.T_world_anchor[:3, :3].T / ERRS[2]) + b.T_world_anchor[:3, 3]
    assert np.abs(wa_l - wb_l).max() < 1e-4
    assert len(wa) > 0 and len(wb) > 0
    # Deterministic in the seed; not-overlapping submaps give no link.
    ln2 = overlap_link(a, b, max_points=500, seed=1)
    assert ln2 is not None and np.array_equal(ln.p_a, ln2.p_a)
    assert overlap_link(subs[0], subs[3]) is None


@pytest.mark.parametrize("formulation", ["relative", "world"])
def test_exact_scales_recovered(exact: tuple, formulation: str) -> None:
    subs, _ = exact
    poses, scales, links = _problem(subs)
    res = optimize_submap_scales(poses, scales, links, formulation=formulation)
    est = np.array([res.scales[s.submap_id] for s in subs])
    # Absolute: the metric anchor baselines fix the common scale; the anchor prior does not bias it.
    np.testing.assert_allclose(est * ERRS, 1.0, atol=1e-3)
    rel = est / est[0]
    np.testing.assert_allclose(rel, ERRS[0] / ERRS, rtol=1e-3)
    assert res.optimized == [s.submap_id for s in subs] and res.fixed == []
    for k, before in res.residual_before.items():
        assert res.residual_after[k] < 1e-3 < before


def test_relative_formulation_does_not_shrink_under_noise(noisy: tuple) -> None:
    subs, _ = noisy
    poses, scales, links = _problem(subs)
    rel = optimize_submap_scales(poses, scales, links, formulation="relative")
    world = optimize_submap_scales(poses, scales, links, formulation="world")
    e_rel = np.array([rel.scales[s.submap_id] for s in subs]) * ERRS
    e_world = np.array([world.scales[s.submap_id] for s in subs]) * ERRS
    # 3% depth noise: the relative residual stays within 1% of the truth, relative and absolute ...
    np.testing.assert_allclose(e_rel, 1.0, atol=0.01)
    # ... while the literal world-frame residual is biased toward shrinking (method.md's pitfall).
    assert e_world.mean() < 0.97


def test_anchor_holds_absolute_scale_when_strong(exact: tuple) -> None:
    subs, _ = exact
    poses, scales, links = _problem(subs)
    scales = {k: 1.0 / ERRS[0] if k == subs[0].submap_id else 1.0 for k in scales}
    res = optimize_submap_scales(poses, scales, links, anchor=subs[0].submap_id, anchor_sigma=1e-6)
    est = np.array([res.scales[s.submap_id] for s in subs])
    np.testing.assert_allclose(est * ERRS, 1.0, atol=1e-3)
    assert subs[0].submap_id in res.reason


def test_window_fixes_outside_submaps(exact: tuple) -> None:
    subs, _ = exact
    poses, _, links = _problem(subs)
    ids = [s.submap_id for s in subs]
    truth = {sid: 1.0 / e for sid, e in zip(ids, ERRS, strict=True)}
    # Older submaps already solved (at the truth); the latest 3 start at 1.
    scales = {sid: (truth[sid] if k < N_SUB - 3 else 1.0) for k, sid in enumerate(ids)}
    win = window_ids(ids, "latest3")
    res = optimize_submap_scales(poses, scales, links, window=win, formulation="relative")
    assert res.optimized == ids[-3:] and res.fixed == [ids[-4]]
    for sid in ids[:-3]:
        assert res.scales[sid] == scales[sid]  # untouched
    for sid in win:
        assert res.scales[sid] == pytest.approx(truth[sid], rel=1e-3)
    assert "anchored" not in res.reason  # the fixed neighbour anchors the window
    assert set(res.residual_before) == {ln.key for ln in links[-3:]}


def test_loop_link_joins_components_and_outliers_are_downweighted(exact: tuple) -> None:
    subs, _ = exact
    poses, scales, links = _problem(subs)
    ids = [s.submap_id for s in subs]
    # Drop the middle overlap: two components, each anchored ...
    split = links[:2] + links[3:]
    res = optimize_submap_scales(poses, scales, split)
    assert ids[0] in res.reason and ids[3] in res.reason
    # ... a loop-style link between submaps 0 and 5 (exact points from the overlap chain's geometry)
    # joins them again; 20% gross outliers in it do not pull the solution (Huber).
    a, b = subs[0], subs[5]
    w = a.world_points(scale=1 / ERRS[0])[::50][:400]
    p_a = (w - a.T_world_anchor[:3, 3]) @ a.T_world_anchor[:3, :3] * ERRS[0]
    p_b = (w - b.T_world_anchor[:3, 3]) @ b.T_world_anchor[:3, :3] * ERRS[5]
    p_b[::5] += np.random.default_rng(0).normal(0, 1.0, p_b[::5].shape)
    loop = SubmapLink(a.submap_id, b.submap_id, p_a, p_b, kind="loop")
    res = optimize_submap_scales(poses, scales, [*split, loop])
    est = np.array([res.scales[s.submap_id] for s in subs])
    np.testing.assert_allclose(est * ERRS, 1.0, atol=5e-3)
    assert res.reason.count("s0") == 1


def test_windows_and_schedule() -> None:
    ids = [f"s{k}" for k in range(12)]
    assert window_ids(ids, "latest3") == ids[-3:]
    assert window_ids(ids, "latest10") == ids[-10:]
    assert window_ids(ids, "all") == ids
    assert window_ids(ids[:2], "latest3") == ids[:2]
    assert [schedule_window(n) for n in range(1, 11)] == ["latest3"] * 4 + ["latest10"] + ["latest3"] * 4 + [
        "latest10"]
    with pytest.raises(InvalidInputError):
        window_ids(ids, "latest5")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError):
        schedule_window(0)


def test_degenerate_inputs() -> None:
    T = np.eye(4)
    res = optimize_submap_scales({"a": T}, {"a": 1.3}, [])
    assert res.scales == {"a": 1.3} and res.optimized == [] and "no links" in res.reason
    pa = np.zeros((5, 3), np.float32)
    with pytest.raises(InvalidInputError, match="no pose"):
        optimize_submap_scales({"a": T}, {"a": 1.0}, [SubmapLink("a", "b", pa, pa)])
    with pytest.raises(InvalidInputError):
        SubmapLink("a", "b", pa, pa[:3])
    with pytest.raises(InvalidInputError):
        optimize_submap_scales({"a": T}, {"a": -1.0}, [])


@pytest.mark.parametrize("formulation", ["relative", "world"])
def test_link_jacobians_match_finite_differences(exact: tuple, formulation: str) -> None:
    from scarf_service.engine.submap_scale import _LinkData

    subs, _ = exact
    ln = overlap_link(subs[2], subs[3], max_points=50)
    assert ln is not None
    Ta, Tb = subs[2].T_world_anchor, subs[3].T_world_anchor
    d = _LinkData(ln, Ta[:3, :3] @ ln.p_a.T.astype(np.float64), Tb[:3, :3] @ ln.p_b.T.astype(np.float64),
                  (Ta[:3, 3] - Tb[:3, 3])[:, None], np.linalg.norm(ln.p_a, axis=1).astype(np.float64),
                  np.linalg.norm(ln.p_b, axis=1).astype(np.float64), 2.0)
    la, lb, h = np.log(1.07), np.log(0.94), 1e-6
    _, ja, jb = d.residual(np.exp(la), np.exp(lb), formulation)  # type: ignore[arg-type]
    fa = (d.residual(np.exp(la + h), np.exp(lb), formulation)[0]  # type: ignore[arg-type]
          - d.residual(np.exp(la - h), np.exp(lb), formulation)[0]) / (2 * h)  # type: ignore[arg-type]
    fb = (d.residual(np.exp(la), np.exp(lb + h), formulation)[0]  # type: ignore[arg-type]
          - d.residual(np.exp(la), np.exp(lb - h), formulation)[0]) / (2 * h)  # type: ignore[arg-type]
    np.testing.assert_allclose(ja, fa, atol=1e-6)
    np.testing.assert_allclose(jb, fb, atol=1e-6)


def test_implausible_solution_is_rejected_and_notes(exact: tuple) -> None:
    subs, _ = exact
    poses, scales, links = _problem(subs)
    ids = [s.submap_id for s in subs]
    # Start the last submap 3x off: the (right) solution changes it by 3x, beyond a limit of 2.
    start = {sid: 1.0 / e for sid, e in zip(ids, ERRS, strict=True)}
    start[ids[-1]] = 3.0
    res = optimize_submap_scales(poses, start, links, window=ids[-2:])
    assert res.reason.startswith("rejected") and res.scales == start and res.optimized == []
    res = optimize_submap_scales(poses, start, links, window=ids[-2:], max_scale_change=5.0)
    assert res.reason.startswith("ok") and res.scales[ids[-1]] == pytest.approx(1 / ERRS[-1], rel=1e-3)
    # Window ids without links are kept and named; repeated links get distinct report keys.
    res = optimize_submap_scales({**poses, "lonely": np.eye(4)}, {**scales, "lonely": 1.2},
                                 [*links, links[-1]], window=[*ids[-2:], "lonely"])
    assert res.scales["lonely"] == 1.2 and "lonely" in res.reason
    assert f"{links[-1].key} #2" in res.residual_before


def _reference_link_factor(d: object, key_of: dict, scales: dict, huber_k: float, point_sigma: float,
                           formulation: str, link_sigma: float | None = None) -> object:
    """The factor before optimization: full residual + LAPACK algebra at every call, no caching."""
    assert link_sigma is None  # the comparison runs without the information cap
    import gtsam

    from scarf_service.engine.robust_scale import huber_sqrt_weights

    a, b = d.link.a, d.link.b
    keys = [key_of[s] for s in (a, b) if s in key_of]
    free_a, free_b, k = a in key_of, b in key_of, len(keys)
    gain = np.sqrt(d.link.weight) / point_sigma

    def error(this: object, v: object, H: list | None) -> np.ndarray:
        s_a = float(np.exp(v.atVector(key_of[a])[0])) if free_a else scales[a]
        s_b = float(np.exp(v.atVector(key_of[b])[0])) if free_b else scales[b]
        r, dr_a, dr_b = d.residual(s_a, s_b, formulation, jac=H is not None)
        w = gain * huber_sqrt_weights(np.sqrt(np.einsum("ij,ij->j", r, r)), huber_k)
        e = (r * w).reshape(-1)
        out = np.zeros(k + 1)
        if H is None:
            out[k] = np.sqrt(float(e @ e))
            return out
        J = np.stack([(c * w).reshape(-1) for c, f in ((dr_a, free_a), (dr_b, free_b)) if f], axis=1)
        G = J.T @ J
        G[np.diag_indices(k)] += 1e-12 * max(float(np.trace(G)), 1e-300)
        L = np.linalg.cholesky(G)
        top = np.linalg.solve(L, J.T @ e)
        out[:k] = top
        out[k] = np.sqrt(max(float(e @ e) - float(top @ top), 0.0))
        Rm = np.zeros((k + 1, k))
        Rm[:k] = L.T
        for j in range(k):
            H[j] = Rm[:, j : j + 1].copy()
        return out

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(k + 1), keys, error)


@pytest.mark.parametrize("formulation", ["relative", "world"])
def test_fast_factor_equals_reference_factor(noisy: tuple, formulation: str, monkeypatch: pytest.MonkeyPatch
                                             ) -> None:
    from scarf_service.bench.global_bench import _chain_problem
    from scarf_service.engine import submap_scale

    subs, _ = noisy
    poses, scales, links = _problem(subs)
    cposes, cscales, clinks = _chain_problem(40, 300, seed=2)
    rng = np.random.default_rng(4)
    cscales = {k: float(rng.uniform(0.8, 1.2)) for k in cscales}
    ids = list(cposes)
    cases = [(poses, scales, links, {}), (poses, scales, links[:2] + links[3:], {}),
             (poses, scales, links, {"window": [s.submap_id for s in subs][-2:]}),
             (cposes, cscales, clinks, {}), (cposes, cscales, clinks[-10:], {"window": ids[-10:]}),
             (cposes, cscales, clinks, {"window": ids[-3:], "huber_k": 0.01})]
    for P, S, L, kw in cases:
        fast = optimize_submap_scales(P, S, L, formulation=formulation, **kw)
        with monkeypatch.context() as m:
            m.setattr(submap_scale, "_link_factor", _reference_link_factor)
            ref = optimize_submap_scales(P, S, L, formulation=formulation, **kw)
        assert fast.reason == ref.reason and fast.optimized == ref.optimized and fast.fixed == ref.fixed
        assert fast.iterations == ref.iterations
        for sid, v in ref.scales.items():
            assert fast.scales[sid] == pytest.approx(v, rel=1e-12)
        for key, v in ref.residual_after.items():
            assert fast.residual_after[key] == pytest.approx(v, rel=1e-9, abs=1e-12)
            assert fast.residual_before[key] == ref.residual_before[key]


def test_link_sigma_caps_what_one_link_is_worth() -> None:
    """Two submaps, one link of 300 exact correspondences that says b must be 10 % larger; b also has a prior
    toward s = 1 of sigma 0.05. Uncapped, the points win outright; capped at the prior's own sigma, link and
    prior count the same and b lands halfway (in log-scale)."""
    rng = np.random.default_rng(3)
    Ta, Tb = np.eye(4), np.eye(4)
    Tb[:3, 3] = [1.0, 0.0, 0.0]
    w = rng.uniform(-2, 2, (300, 3)) + np.array([0.5, 0.0, 4.0])
    link = SubmapLink("a", "b", (w - Ta[:3, 3]).astype(np.float32), ((w - Tb[:3, 3]) / 1.1).astype(np.float32))
    poses, scales = {"a": Ta, "b": Tb}, {"a": 1.0, "b": 1.0}
    kw = {"window": ["b"], "prior_sigma": 0.05, "huber_k": 10.0}  # no robust down-weighting in this test
    free = optimize_submap_scales(poses, scales, [link], **kw)
    capped = optimize_submap_scales(poses, scales, [link], link_sigma=0.05, **kw)
    assert free.scales["b"] == pytest.approx(1.1, rel=1e-3)  # three hundred points outweigh the prior
    assert np.log(capped.scales["b"]) == pytest.approx(0.5 * np.log(1.1), abs=0.005)
    assert free.scales["a"] == capped.scales["a"] == 1.0  # held fixed outside the window
    with pytest.raises(InvalidInputError, match="link_sigma"):
        optimize_submap_scales(poses, scales, [link], link_sigma=0.0)


def _two_submap_link(ratio: float) -> tuple[dict, dict, SubmapLink]:
    """Submaps a and b 1 m apart and one link of 300 exact correspondences that says b is ``ratio`` too small."""
    rng = np.random.default_rng(3)
    Ta, Tb = np.eye(4), np.eye(4)
    Tb[:3, 3] = [1.0, 0.0, 0.0]
    w = rng.uniform(-2, 2, (300, 3)) + np.array([0.5, 0.0, 4.0])
    link = SubmapLink("a", "b", (w - Ta[:3, 3]).astype(np.float32), ((w - Tb[:3, 3]) / ratio).astype(np.float32))
    return {"a": Ta, "b": Tb}, {"a": 1.0, "b": 1.0}, link


def test_per_submap_priors_follow_the_depth_source() -> None:
    """Own priors toward s = 1 replace the weak prior and the anchor; a submap whose depth is scaled by the poses
    (prior None) is held; a link's own sigma overrides the solver's link_sigma."""
    poses, scales, link = _two_submap_link(1.1)
    kw = {"huber_k": 10.0}
    both = optimize_submap_scales(poses, scales, [link], prior_sigmas={"a": 0.05, "b": 0.05}, link_sigma=0.05, **kw)
    # link and two priors of the same sigma: the 10 % split three ways, a shrinks and b grows by a third each
    assert np.log(both.scales["b"]) == pytest.approx(np.log(1.1) / 3, abs=0.005)
    assert np.log(both.scales["a"]) == pytest.approx(-np.log(1.1) / 3, abs=0.005)
    held = optimize_submap_scales(poses, scales, [link], prior_sigmas={"a": None, "b": 0.05}, link_sigma=0.05, **kw)
    assert held.scales["a"] == 1.0 and "a" not in held.optimized
    assert np.log(held.scales["b"]) == pytest.approx(0.5 * np.log(1.1), abs=0.005)
    weak = SubmapLink(link.a, link.b, link.p_a, link.p_b, sigma=0.5)  # an unsolved overlap frame: worth little
    little = optimize_submap_scales(poses, scales, [weak], prior_sigmas={"a": None, "b": 0.05}, link_sigma=0.05, **kw)
    assert abs(np.log(little.scales["b"])) < 0.02 * np.log(1.1) * 10


def test_overlap_link_sigma_from_how_well_the_shared_frame_was_solved(exact: tuple) -> None:
    a, b = exact[0][0], exact[0][1]
    assert overlap_link(a, b).sigma is None  # no sigmas asked for: the solver's link_sigma applies
    solved = {"frame_opt": {"solved": [True] * len(a.keyframe_ids)}}
    a2 = dataclasses.replace(a, diagnostics=solved)
    b2 = dataclasses.replace(b, diagnostics=solved)
    assert overlap_link(a2, b2, solved_sigma=0.01, unsolved_sigma=0.05).sigma == pytest.approx(np.hypot(0.01, 0.01))
    assert overlap_link(a2, b, solved_sigma=0.01, unsolved_sigma=0.05).sigma == pytest.approx(np.hypot(0.01, 0.05))


def test_accept_gate_never_raises_a_submaps_link_residual(noisy: tuple) -> None:
    subs, _ = noisy
    poses, scales, links = _problem(subs)
    priors = dict.fromkeys(poses, 0.02)
    res = optimize_submap_scales(poses, scales, links, prior_sigmas=priors, accept_gate=True)
    for sid in poses:
        mine = [k for k in res.residual_before if sid in k.split("->")]
        assert sum(res.residual_after[k] for k in mine) <= sum(res.residual_before[k] for k in mine) + 1e-9


def test_fresh_start_puts_the_window_at_the_prior_and_keeps_the_rest() -> None:
    scales = {"a": 1.03, "b": 0.98, "c": 1.01, "m": 1.02}
    start = fresh_start(scales, ["b", "c", "m"], {"a": 0.02, "b": 0.02, "c": 0.02, "m": None})
    assert start == {"a": 1.03, "b": 1.0, "c": 1.0, "m": 1.02}  # a outside the window, m held (pose-scaled)
    assert fresh_start(scales, ["a"]) == {**scales, "a": 1.0}  # no priors: the window only
    assert scales["b"] == 0.98  # the input is not changed


def _windows_then_all(subs: list, links: list[SubmapLink], fresh: bool, **kw: object) -> dict[str, float]:
    """The live sequence of map jobs, one submap done at a time: ``schedule_window`` after each of submaps 2..N
    (over the submaps done so far), then the whole map; each window from the current scales or ``fresh_start``."""
    ids = [s.submap_id for s in subs]
    poses = {s.submap_id: s.T_world_anchor for s in subs}
    priors = kw.get("prior_sigmas")
    scales = dict.fromkeys(ids, 1.0)
    steps = [(ids[:k], window_ids(ids[:k], schedule_window(k))) for k in range(2, len(ids) + 1)]
    for done, win in [*steps, (ids, ids)]:
        mine = [ln for ln in links if ln.a in done and ln.b in done and (ln.a in win or ln.b in win)]
        cur = {s: scales[s] for s in done}
        start = fresh_start(cur, win, priors) if fresh else cur  # type: ignore[arg-type]
        scales.update(optimize_submap_scales({s: poses[s] for s in done}, start, mine, window=win,
                                             **kw).scales)  # type: ignore[arg-type]
    return scales


@pytest.mark.parametrize("depth_noise", [0.0, 0.01])
def test_whole_map_solve_from_fresh_start_does_not_depend_on_earlier_windows(depth_noise: float) -> None:
    """A chain of 4 submaps (depth 2.1 / 3.3 / 0.8 / -0.3 % long), priors of 2 %, overlap links of 1.4 %, the accept
    gate on: solved window by window as the submaps arrive, the third submap is pulled toward its 3.3 % neighbour
    while it is the chain's end. From the current scales the gate then compares the whole-map solution against that
    move and part of it sticks: the end differs from one batch solve. From ``fresh_start`` every window is decided
    against s = 1 and the whole-map solve is the batch solve."""
    subs, _ = analytic_submaps(4, scale_errors=np.exp([0.021, 0.033, 0.008, -0.003]), depth_noise=depth_noise,
                               seed=3)
    links = [overlap_link(a, b) for a, b in itertools.pairwise(subs)]
    for ln in links:
        assert ln is not None
        ln.sigma = 0.014
    ids = [s.submap_id for s in subs]
    kw = {"prior_sigmas": dict.fromkeys(ids, 0.02), "link_sigma": 0.05, "accept_gate": True}
    batch = optimize_submap_scales({s.submap_id: s.T_world_anchor for s in subs}, dict.fromkeys(ids, 1.0),
                                   links, **kw).scales  # type: ignore[arg-type]
    fresh = _windows_then_all(subs, links, True, **kw)  # type: ignore[arg-type]
    stale = _windows_then_all(subs, links, False, **kw)  # type: ignore[arg-type]
    assert fresh == pytest.approx(batch, abs=1e-9)
    assert max(abs(np.log(stale[s] / batch[s])) for s in ids) > 2e-4


def _line_links(ratios: dict[tuple[str, str], float]) -> tuple[dict, list]:
    """Submaps on a line 1 m apart and, per pair (a, b), a link of 300 exact correspondences that says
    ``log(s_b / s_a) = log(ratio)``: (poses, link data at unit scales)."""
    rng = np.random.default_rng(5)
    ids = sorted({sid for pair in ratios for sid in pair})
    poses = {}
    for k, sid in enumerate(ids):
        T = np.eye(4)
        T[:3, 3] = [float(k), 0.0, 0.0]
        poses[sid] = T
    data = []
    for (a, b), ratio in ratios.items():
        w = rng.uniform(-2, 2, (300, 3)) + np.array([0.5, 0.0, 4.0])
        ln = SubmapLink(a, b, (w - poses[a][:3, 3]).astype(np.float32),
                        ((w - poses[b][:3, 3]) / ratio).astype(np.float32), sigma=0.014)
        data.append(link_data(ln, poses, dict.fromkeys(ids, 1.0)))
    return poses, data


def test_link_log_ratio_is_what_the_link_alone_says() -> None:
    _, (d,) = _line_links({("a", "b"): 1.04})
    for s_b in (1.0, 1.03, 1.1):  # from any start, with a at its true scale
        assert link_log_ratio(d, 1.0, s_b, "relative", 10.0) == pytest.approx(np.log(1.04), abs=1e-6)
        assert link_log_ratio(d, 1.0, s_b, "world", 10.0) == pytest.approx(np.log(1.04), abs=1e-6)


def test_huber_release_needs_a_large_prior_residual_and_agreeing_links() -> None:
    """An interior submap b left 3 % (1.5 prior sigmas) off s = 1: released where both its links put it at +5 %,
    kept Gaussian where one says +5 % and the other -5 %, or where it is within one sigma. A chain end (one link)
    is released where its neighbour's prior and other link agree about the neighbour, not where they do not."""
    sig = dict.fromkeys("abc", 0.02)
    solved = {"a": 1.0, "b": np.exp(0.03), "c": 1.0}
    kw = {"formulation": "relative", "huber_k": 10.0, "link_sigma": 0.05}
    _, agree = _line_links({("a", "b"): np.exp(0.05), ("b", "c"): np.exp(-0.05)})
    _, split = _line_links({("a", "b"): np.exp(0.05), ("b", "c"): np.exp(0.05)})
    assert huber_release(agree, solved, sig, 1.0, **kw) == {"b"}  # type: ignore[arg-type]
    assert huber_release(split, solved, sig, 1.0, **kw) == set()  # type: ignore[arg-type]
    assert huber_release(agree, {**solved, "b": np.exp(0.015)}, sig, 1.0, **kw) == set()  # type: ignore[arg-type]
    end = {"a": np.exp(0.03), "b": 1.0, "c": 1.0}
    _, confirmed = _line_links({("a", "b"): np.exp(-0.05), ("b", "c"): 1.0})
    _, doubtful = _line_links({("a", "b"): np.exp(-0.05), ("b", "c"): np.exp(0.08)})
    assert huber_release(confirmed, end, sig, 1.0, **kw) == {"a"}  # type: ignore[arg-type]
    assert huber_release(doubtful, end, sig, 1.0, **kw) == set()  # type: ignore[arg-type]


def test_heavy_tailed_prior_where_links_agree_corrects_an_outlying_submap() -> None:
    """A chain of 4 exact submaps, the first one's depth 5 % short: Gaussian priors of 2 % leave it short; with
    ``prior_huber_where="agree"`` its prior is heavy-tailed (its neighbour is confirmed) and it moves closer to
    the truth, as with every prior heavy-tailed; the reason names it."""
    errs = np.array([np.exp(-0.05), 1.0, 1.0, 1.0])
    subs, _ = analytic_submaps(4, scale_errors=errs, seed=3)
    poses, scales, links = _problem(subs)
    for ln in links:
        ln.sigma = 0.014
    ids = [s.submap_id for s in subs]
    kw = {"prior_sigmas": dict.fromkeys(ids, 0.02), "link_sigma": 0.05}
    gauss = optimize_submap_scales(poses, scales, links, **kw)  # type: ignore[arg-type]
    every = optimize_submap_scales(poses, scales, links, prior_huber=1.0, **kw)  # type: ignore[arg-type]
    agree = optimize_submap_scales(poses, scales, links, prior_huber=1.0, prior_huber_where="agree",
                                   **kw)  # type: ignore[arg-type]
    left = {name: abs(np.log(r.scales[ids[0]] * errs[0])) for name, r in (("gauss", gauss), ("agree", agree))}
    assert left["agree"] < left["gauss"] - 0.003
    assert agree.scales == pytest.approx(every.scales, rel=1e-6)
    assert ids[0] in agree.reason and "heavy-tailed" in agree.reason and "heavy-tailed" not in every.reason
    with pytest.raises(InvalidInputError, match="prior_huber_where"):
        optimize_submap_scales(poses, scales, links, prior_huber=1.0, prior_huber_where="some",  # type: ignore[arg-type]
                               **kw)  # type: ignore[arg-type]
