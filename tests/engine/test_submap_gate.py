"""The metric gate of submap opt (``engine.submap_gate``) on exact synthetic submaps of the analytic room."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from scarf_service.bench.global_bench import analytic_submaps
from scarf_service.engine.submap_gate import metric_cost_provider, transfer_cost
from scarf_service.engine.submap_scale import optimize_submap_scales, overlap_link


def _chain(errors: list[float]) -> tuple[dict, dict, dict, list]:
    subs, _ = analytic_submaps(len(errors), scale_errors=errors, depth_noise=0.01, seed=5)
    links = [overlap_link(a, b) for a, b in itertools.pairwise(subs)]
    assert all(ln is not None for ln in links)
    by_id = {s.submap_id: s for s in subs}
    return by_id, {s: sm.T_world_anchor for s, sm in by_id.items()}, dict.fromkeys(by_id, 1.0), links


def test_transfer_cost_is_lowest_at_the_true_scale() -> None:
    subs, _, _, _ = _chain([1.0, 1.06])
    for sid, err in zip(subs, (1.0, 1.06), strict=True):
        cost = transfer_cost(subs[sid])
        assert cost is not None
        grid = np.exp(np.linspace(-0.12, 0.12, 25))
        best = grid[int(np.argmin(cost(grid)))]
        assert abs(np.log(best * err)) < 0.02  # the true scale is 1 / err
        refuse, z = cost.significant_rise(1 / err, 1.06 / err)
        assert refuse and z > 2  # 6 % off the true scale is seen
        assert not cost.significant_rise(1 / err, 1 / err * 1.0001)[0]  # no step, no verdict


def test_a_right_submap_pulled_toward_a_wrong_neighbour_is_held() -> None:
    # s002's depth is 3 % too long and its scale is held (outside the window): the links pull s001 (right) toward it
    # by less than the solve's own uncertainty of s001 (prior 3 %, two links of 3 %: 1.7 %).
    subs, poses, scales, links = _chain([1.0, 1.0, 1.03])
    kw = {"window": ["s000", "s001"], "prior_sigmas": dict.fromkeys(subs, 0.03), "link_sigma": 0.03}
    free = optimize_submap_scales(poses, scales, links, **kw)
    assert np.log(free.scales["s001"]) > 0.005  # without the gate the right submap is made worse
    gated = optimize_submap_scales(poses, scales, links, metric_cost=metric_cost_provider(subs), **kw)
    assert gated.scales["s001"] == 1.0
    assert "held (own transfers worse at the new scale): s001" in gated.reason
    assert abs(np.log(gated.scales["s000"])) < abs(np.log(free.scales["s000"]))
    # A move beyond the solve's uncertainty is what the links measured: not put to the check.
    strong = {**kw, "link_sigma": 0.005}
    moved = optimize_submap_scales(poses, scales, links, **strong)
    both = optimize_submap_scales(poses, scales, links, metric_cost=metric_cost_provider(subs), **strong)
    assert np.log(moved.scales["s001"]) > 0.01
    assert both.scales == pytest.approx(moved.scales)


def test_a_wrong_submap_corrected_by_its_neighbours_is_kept() -> None:
    subs, poses, scales, links = _chain([1.0, 1.02, 1.0])
    kw = {"prior_sigmas": {"s000": None, "s001": 0.03, "s002": None}, "link_sigma": 0.03}
    free = optimize_submap_scales(poses, scales, links, **kw)
    gated = optimize_submap_scales(poses, scales, links, metric_cost=metric_cost_provider(subs), **kw)
    assert abs(np.log(free.scales["s001"] * 1.02)) < abs(np.log(1.02)) / 2  # the links correct it ...
    assert gated.scales["s001"] == pytest.approx(free.scales["s001"])  # ... and the gate keeps it
    assert "held" not in gated.reason


def test_a_heavy_tailed_prior_lets_the_links_correct_a_submap_far_off() -> None:
    # s002's depth is 8 % too long, far beyond its 2 % prior; its neighbour is right and held.
    _, poses, scales, links = _chain([1.0, 1.0, 1.08])
    kw = {"prior_sigmas": {"s000": None, "s001": None, "s002": 0.02}, "link_sigma": 0.014}
    gauss = optimize_submap_scales(poses, scales, links, **kw)
    huber = optimize_submap_scales(poses, scales, links, prior_huber=1.0, **kw)
    err_g, err_h = (abs(np.log(r.scales["s002"] * 1.08)) for r in (gauss, huber))
    assert err_h < 0.5 * err_g  # the Gaussian prior holds back most of the correction (4.6 of 7.7 %), Huber less
    # A submap within its prior is solved the same way either way.
    _, poses, scales, links = _chain([1.0, 1.0, 1.01])
    same = [optimize_submap_scales(poses, scales, links, prior_huber=h, **kw).scales["s002"] for h in (None, 1.0)]
    assert same[1] == pytest.approx(same[0], abs=1e-6)
