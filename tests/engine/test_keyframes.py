"""Keyframe selection on scripted trajectories (exact poses, known thresholds)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from scarf_service.engine.config import MapConfig
from scarf_service.engine.keyframes import KeyframeSelector, view_angle_deg
from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.se3 import make_pose


def _yaw(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])


def _run(sel: KeyframeSelector, poses: list[np.ndarray], dt: float = 0.4) -> list[bool]:
    return [sel.decide(k * dt, T).selected for k, T in enumerate(poses)]


def test_first_frame_is_kept() -> None:
    d = KeyframeSelector(MapConfig()).decide(5.0, np.eye(4))
    assert d.selected and d.reason == "first frame"
    assert d.tau_t == pytest.approx(0.2)
    assert d.d_max == pytest.approx(20 * 0.2)


def test_pure_translation_steps_follow_tau_t() -> None:
    sel = KeyframeSelector(MapConfig())
    poses = [make_pose(np.eye(3), [0.07 * k, 0.0, 0.0]) for k in range(10)]
    kept = _run(sel, poses)
    # 0.07 m steps: 0.14 m < 0.2 m, 0.21 m >= 0.2 m -> every third frame
    assert kept == [True, False, False, True, False, False, True, False, False, True]
    d = sel.decide(10 * 0.4, make_pose(np.eye(3), [0.63 + 0.05, 0.0, 0.0]))
    assert not d.selected and d.reason == "below thresholds: translation 0.05 m, rotation 0.0 deg"
    d = sel.decide(11 * 0.4, make_pose(np.eye(3), [0.63 + 0.25, 0.0, 0.0]))
    assert d.selected and d.reason == "translation 0.25 m >= tau_t 0.20 m"


def test_pure_rotation_steps_follow_tau_r() -> None:
    sel = KeyframeSelector(MapConfig())
    poses = [make_pose(_yaw(4.0 * k), np.zeros(3)) for k in range(8)]
    kept = _run(sel, poses)
    # 4 deg per frame: 8 deg < 10 deg, 12 deg >= 10 deg -> every third frame
    assert kept == [True, False, False, True, False, False, True, False]
    d = sel.decide(10.0, make_pose(_yaw(24.0 + 12.0), np.zeros(3)))
    assert d.selected and d.reason == "rotation 12.0 deg >= 10.0 deg"


def test_roll_about_the_optical_axis_does_not_change_the_view_direction() -> None:
    a = math.radians(30.0)
    roll = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    assert view_angle_deg(np.eye(4), make_pose(roll, np.zeros(3))) == pytest.approx(0.0, abs=1e-6)
    assert view_angle_deg(np.eye(4), make_pose(_yaw(30.0), np.zeros(3))) == pytest.approx(30.0)


def test_too_fast_frames_are_dropped() -> None:
    sel = KeyframeSelector(MapConfig())
    assert sel.decide(0.0, np.eye(4)).selected
    d = sel.decide(0.1, make_pose(_yaw(45.0), [1.0, 0.0, 0.0]))
    assert not d.selected and d.reason == "dt 0.10 s < min_dt 0.32 s"
    # the rejected frame did not become the reference: the next one is measured from t = 0
    d = sel.decide(0.35, make_pose(np.eye(3), [0.3, 0.0, 0.0]))
    assert d.selected and d.reason.startswith("translation 0.30 m")


def test_backwards_timestamp_is_refused_and_changes_nothing() -> None:
    sel = KeyframeSelector(MapConfig())
    sel.decide(10.0, np.eye(4))
    before = sel.state_dict()
    d = sel.decide(9.0, make_pose(np.eye(3), [5.0, 0.0, 0.0]))
    assert not d.selected and "earlier than the last keyframe" in d.reason
    after = sel.state_dict()
    assert after["last_timestamp"] == before["last_timestamp"] and after["last_pose"] == before["last_pose"]


def test_invalid_input_raises() -> None:
    sel = KeyframeSelector(MapConfig())
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(GeometryError):
        sel.decide(0.0, bad)
    with pytest.raises(GeometryError):
        sel.decide(0.0, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InvalidInputError):
        sel.decide(float("inf"), np.eye(4))
    with pytest.raises(InvalidInputError):
        sel.observe_batch(-1.0)
    with pytest.raises(InvalidInputError):
        sel.observe_batch(3.0, sky_fraction=1.5)


def test_adaptive_tau_t_rises_in_open_space_and_falls_back_in_near_field() -> None:
    sel = KeyframeSelector(MapConfig())
    sel.observe_batch(30.0)  # open: 0.2 -> 0.4
    assert sel.tau_t == pytest.approx(0.4)
    poses = [make_pose(np.eye(3), [0.3 * k, 0.0, 0.0]) for k in range(3)]
    # with tau_t 0.4 a 0.3 m step is no longer enough, 0.6 m is
    assert _run(sel, poses) == [True, False, True]
    sel.observe_batch(25.0)
    assert sel.tau_t == pytest.approx(0.8)
    sel.observe_batch(40.0)
    assert sel.tau_t == pytest.approx(1.0)  # capped at tau_t_max
    sel.observe_batch(float("nan"))  # no depth information: unchanged
    assert sel.tau_t == pytest.approx(1.0)
    sel.observe_batch(3.0)  # near field: back to the base value
    assert sel.tau_t == pytest.approx(0.2)
    sel.observe_batch(3.0, sky_fraction=0.6)  # much sky counts as open
    assert sel.tau_t == pytest.approx(0.4)
    sel.observe_batch(float("inf"))
    assert sel.tau_t == pytest.approx(0.8)


def test_d_max_follows_spacing_and_cap() -> None:
    cfg = MapConfig()
    sel = KeyframeSelector(cfg)
    assert sel.d_max == pytest.approx(cfg.alpha * cfg.tau_t)
    for k, x in enumerate([0.0, 0.3, 0.6, 0.9]):
        d = sel.decide(k * 0.4, make_pose(np.eye(3), [x, 0.0, 0.0]))
    assert d.d_max == pytest.approx(20 * 0.3)  # median spacing 0.3 m > tau_t 0.2 m
    for k, x in enumerate([4.0, 8.0, 12.0, 16.0, 20.0]):
        d = sel.decide(2.0 + k * 0.4, make_pose(np.eye(3), [x, 0.0, 0.0]))
    assert d.d_max == pytest.approx(cfg.d_max_cap)


def test_fixed_mode_never_adapts() -> None:
    sel = KeyframeSelector(MapConfig(keyframe_selection="fixed", tau_t=0.3))
    sel.observe_batch(100.0, sky_fraction=0.9)
    assert sel.tau_t == pytest.approx(0.3)
    poses = [make_pose(np.eye(3), [0.1 * k, 0.0, 0.0]) for k in range(7)]
    assert _run(sel, poses) == [True, False, False, True, False, False, True]


def test_all_mode_keeps_every_frame() -> None:
    sel = KeyframeSelector(MapConfig(keyframe_selection="all"))
    poses = [np.eye(4)] * 5
    assert _run(sel, poses, dt=0.01) == [True] * 5
    assert not sel.decide(-1.0, np.eye(4)).selected  # still refuses going back in time


def test_state_round_trip_gives_identical_decisions() -> None:
    cfg = MapConfig()
    rng = np.random.default_rng(3)
    steps = []
    t, x, yaw = 0.0, 0.0, 0.0
    for _ in range(40):
        t += float(rng.uniform(0.1, 0.5))
        x += float(rng.uniform(0.0, 0.15))
        yaw += float(rng.uniform(-4.0, 4.0))
        steps.append((t, make_pose(_yaw(yaw), [x, 0.0, 0.1 * x])))
    ref = KeyframeSelector(cfg)
    a = KeyframeSelector(cfg)
    ref_out = []
    out = []
    for k, (ts, T) in enumerate(steps):
        if k == 20:
            ref.observe_batch(35.0)
            a.observe_batch(35.0)
            a = KeyframeSelector.from_state(cfg, json.loads(json.dumps(a.state_dict())))
        ref_out.append(ref.decide(ts, T))
        out.append(a.decide(ts, T))
    assert [(d.selected, d.reason, d.tau_t, d.d_max) for d in out] == [
        (d.selected, d.reason, d.tau_t, d.d_max) for d in ref_out
    ]
    assert a.state_dict() == ref.state_dict()
    assert 5 < sum(d.selected for d in out) < 40


def test_from_state_rejects_malformed_state() -> None:
    with pytest.raises(InvalidInputError):
        KeyframeSelector.from_state(MapConfig(), {"tau_t": "x"})
    with pytest.raises(InvalidInputError):
        KeyframeSelector.from_state(MapConfig(), {"tau_t": 0.2, "last_timestamp": 1.0, "last_pose": None})
