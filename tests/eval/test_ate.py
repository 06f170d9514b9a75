"""ATE after SE(3) / Sim(3) Umeyama alignment, checked against known transforms and against evo."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.synthetic import layout_trajectory
from scarf_service.errors import InvalidInputError
from scarf_service.eval.ate import associate_by_time, ate
from scarf_service.geometry.se3 import make_pose
from scarf_service.sim.drift import axis_angle_rotmat, simulate_drift


def _sim3(T: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    return out


def test_known_sim3_is_removed_exactly() -> None:
    Tg = layout_trajectory("room", 50)
    R = axis_angle_rotmat(np.array([0.3, -1.0, 0.2]), np.array([0.7]))[0]
    Te = _sim3(Tg, 2.5, R, np.array([1.0, -2.0, 3.0]))
    r = ate(Te, Tg, with_scale=True)
    assert r.rmse < 1e-12 and r.max < 1e-12
    assert r.alignment.s == pytest.approx(1 / 2.5)
    np.testing.assert_allclose(r.T_aligned, Tg, atol=1e-12)
    # SE(3) cannot undo the scale: the error is the residual of the best rigid fit
    r_se3 = ate(Te, Tg, with_scale=False)
    assert r_se3.alignment.s == 1.0 and r_se3.rmse > 0.5
    assert r.to_dict()["n"] == 50


def test_known_offset_without_alignment() -> None:
    Tg = layout_trajectory("corridor", 30)
    Te = Tg.copy()
    Te[:, :3, 3] += [0.0, 0.0, 0.3]
    r = ate(Te, Tg, align=False)
    assert r.rmse == pytest.approx(0.3) and r.std == pytest.approx(0.0, abs=1e-12)
    assert ate(Te, Tg).rmse < 1e-12  # SE(3) alignment removes a constant offset


@pytest.mark.parametrize("with_scale", [False, True])
def test_matches_evo_ape(with_scale: bool) -> None:
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    Tg = layout_trajectory("corridor", 120)
    Te = simulate_drift(Tg, seed=3, trans_sigma=0.03, yaw_sigma=0.01, scale_sigma=0.01)
    Te[:, :3, 3] *= 1.2
    ts = np.arange(120) * 0.1
    ours = ate(Te, Tg, with_scale=with_scale)
    ref = PoseTrajectory3D(poses_se3=list(Tg), timestamps=ts)
    est = PoseTrajectory3D(poses_se3=list(Te), timestamps=ts)
    est.align(ref, correct_scale=with_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    st = ape.get_all_statistics()
    for k in ("rmse", "mean", "median", "max", "min", "std"):
        assert getattr(ours, k) == pytest.approx(st[k], abs=1e-6)
    np.testing.assert_allclose(ours.errors, ape.error, atol=1e-6)


def test_association_and_errors() -> None:
    ia, ib = associate_by_time(np.array([0.0, 0.1, 0.2, 0.3]), np.array([0.305, 0.005, 0.099, 0.5]), 0.01)
    np.testing.assert_array_equal(ia, [0, 1, 3])
    np.testing.assert_array_equal(ib, [1, 2, 0])
    with pytest.raises(InvalidInputError):
        ate(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (4, 1, 1)))
    with pytest.raises(InvalidInputError):
        empty = make_pose(np.eye(3), np.zeros(3))[None][:0]
        ate(empty, empty, align=False)
