"""Loop-closure edges: SIFT matches between two frames that revisit a place, verified with the poses,
become exact 3-D correspondences between the two submaps."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.bench.global_bench import render_sequence, submap_from_frames
from scarf_service.datasets.analytic import orbit_trajectory
from scarf_service.engine.loops import is_loop_candidate, loop_link
from scarf_service.engine.matching.sift import SiftMatcher
from scarf_service.engine.submap_scale import optimize_submap_scales
from scarf_service.errors import InvalidInputError

W, H = 320, 240
ERR_A, ERR_B = 1.0, 1.08


@pytest.fixture(scope="module")
def revisit() -> tuple:
    # Pass 1 and, "later", pass 2 over the same place on a slightly different path.
    seq1 = render_sequence(orbit_trajectory(3, arc_deg=20.0), width=W, height=H)
    seq2 = render_sequence(orbit_trajectory(3, radius=1.35, height=-0.1, arc_deg=20.0, start_deg=-86.0),
                           width=W, height=H)
    a = submap_from_frames("early", seq1, [0, 1, 2], scale_error=ERR_A)
    b = submap_from_frames("late", seq2, [0, 1, 2], scale_error=ERR_B)
    return a, b, seq1, seq2


@pytest.fixture(scope="module")
def matcher() -> SiftMatcher:
    return SiftMatcher(max_features=1500)


def test_loop_link_gives_exact_correspondences(revisit: tuple, matcher: SiftMatcher) -> None:
    a, b, seq1, seq2 = revisit
    link, why = loop_link(a, 1, b, 1, seq1.images[1], seq2.images[1], seq1.poses[1], seq2.poses[1], matcher)
    assert link is not None, why
    assert why.startswith("ok") and link.kind == "loop" and (link.a, link.b) == ("early", "late")
    assert len(link) >= 30 and link.info["verified"] >= len(link)
    # With the true scales both ends of a correspondence are the same surface point (nearest-pixel
    # lookup: about a pixel's footprint, ~1 cm here).
    wa = link.p_a @ (a.T_world_anchor[:3, :3].T / ERR_A) + a.T_world_anchor[:3, 3]
    wb = link.p_b @ (b.T_world_anchor[:3, :3].T / ERR_B) + b.T_world_anchor[:3, 3]
    d = np.linalg.norm(wa - wb, axis=1)
    assert np.median(d) < 0.015 and np.percentile(d, 90) < 0.04
    # The loop edge alone fixes the late submap's scale against the early one (held fixed).
    res = optimize_submap_scales({"early": a.T_world_anchor, "late": b.T_world_anchor},
                                 {"early": 1.0, "late": 1.0}, [link], window=["late"])
    assert res.fixed == ["early"] and res.scales["late"] == pytest.approx(1 / ERR_B, rel=0.01)


def test_wrong_poses_or_no_overlap_give_no_edge(revisit: tuple, matcher: SiftMatcher) -> None:
    a, b, seq1, seq2 = revisit
    # A pose that disagrees with the images (3 degrees of tilt): the epipolar check alone rejects the
    # matches (350 of 352 pass with the right pose).
    c, s = np.cos(np.deg2rad(3.0)), np.sin(np.deg2rad(3.0))
    T_bad = seq2.poses[1].copy()
    T_bad[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ T_bad[:3, :3]
    link, why = loop_link(a, 1, b, 1, seq1.images[1], seq2.images[1], seq1.poses[1], T_bad, matcher,
                          use_depth=False)
    assert link is None and "verified" in why
    # Stricter inlier requirement than the scene offers.
    link, why = loop_link(a, 1, b, 1, seq1.images[1], seq2.images[1], seq1.poses[1], seq2.poses[1], matcher,
                          min_inliers=100_000)
    assert link is None and "too few" in why
    # Same submap: no edge between submaps.
    link, why = loop_link(a, 0, a, 2, seq1.images[0], seq1.images[2], seq1.poses[0], seq1.poses[2], matcher)
    assert link is None and "both loop frames" in why
    with pytest.raises(InvalidInputError):
        loop_link(a, 5, b, 1, seq1.images[1], seq2.images[1], seq1.poses[1], seq2.poses[1], matcher)


def test_loop_candidate_rule() -> None:
    T = orbit_trajectory(3, arc_deg=20.0)
    assert is_loop_candidate(T[0], T[2], 0.0, 10.0)
    assert not is_loop_candidate(T[0], T[2], 0.0, 1.0)  # too close in time
    far = T[2].copy()
    far[:3, 3] += [5.0, 0, 0]
    assert not is_loop_candidate(T[0], far, 0.0, 10.0)
    turned = orbit_trajectory(2, arc_deg=90.0)
    assert not is_loop_candidate(turned[0], turned[1], 0.0, 10.0)


def test_images_at_another_resolution_map_onto_the_pixel_grid(revisit: tuple, matcher: SiftMatcher) -> None:
    import cv2

    a, b, seq1, seq2 = revisit
    big_a = cv2.resize(seq1.images[1], (2 * W, 2 * H), interpolation=cv2.INTER_LINEAR)
    big_b = cv2.resize(seq2.images[1], (2 * W, 2 * H), interpolation=cv2.INTER_LINEAR)
    link, why = loop_link(a, 1, b, 1, big_a, big_b, seq1.poses[1], seq2.poses[1], matcher)
    assert link is not None, why
    wa = link.p_a @ (a.T_world_anchor[:3, :3].T / ERR_A) + a.T_world_anchor[:3, 3]
    wb = link.p_b @ (b.T_world_anchor[:3, :3].T / ERR_B) + b.T_world_anchor[:3, 3]
    assert np.median(np.linalg.norm(wa - wb, axis=1)) < 0.015
