"""Pose-aware match verification against exact correspondences of the analytic room."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.analytic import default_room, look_at, orbit_trajectory
from scarf_service.engine.matching.base import Matches
from scarf_service.engine.matching.verify import (
    depth_interval_transfer_distance,
    fundamental_from_poses,
    sampson_distance,
    verify_matches,
)
from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.projection import project_points, sample_nearest, unproject_pixels
from scarf_service.geometry.se3 import make_pose, relative_pose, transform_points

W, H = 320, 240
K = np.array([[260.0, 0.0, (W - 1) / 2], [0.0, 260.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
N_CORRECT = 700


def exact_correspondences(
    scene,
    T_a: np.ndarray,
    T_b: np.ndarray,
    depth_a: np.ndarray,
    depth_b: np.ndarray,
    rng: np.random.Generator,
    n: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Random pixels of a (valid depth) and their exact, unoccluded images in b: (uv_a, uv_b) (n, 2)."""
    uv = rng.uniform([0, 0], [W - 1, H - 1], size=(8 * n, 2))
    z, ok = sample_nearest(depth_a, uv)
    uv_a = np.rint(uv[ok & (z > 0)])  # pixel centres: the rendered depth is exact there
    z = sample_nearest(depth_a, uv_a)[0].astype(np.float64)
    p_b = transform_points(relative_pose(T_b, T_a), unproject_pixels(uv_a, z, K))
    uv_b, zb = project_points(p_b, K)
    zb_map, inside = sample_nearest(depth_b, uv_b)
    visible = inside & (zb > 0) & (np.abs(zb_map - zb) < 0.01 * zb)  # not occluded in b
    return uv_a[visible][:n], uv_b[visible][:n]


@pytest.fixture(scope="module")
def pair() -> dict:
    scene = default_room(0)
    T = orbit_trajectory(6, arc_deg=30.0)
    T_a, T_b = T[0], T[2]  # 0.25 m baseline, depths 1.9-3.9 m
    d_a = scene.render(K, W, H, T_a)[1]
    d_b = scene.render(K, W, H, T_b)[1]
    rng = np.random.default_rng(0)
    uv_a, uv_b = exact_correspondences(scene, T_a, T_b, d_a, d_b, rng, N_CORRECT)
    assert len(uv_a) == N_CORRECT
    uv_a = uv_a + rng.normal(0, 0.5, uv_a.shape)  # keypoint noise
    uv_b = uv_b + rng.normal(0, 0.5, uv_b.shape)
    n_out = round(N_CORRECT * 0.3 / 0.7)  # outliers are 30% of all matches
    out_a = rng.uniform([0, 0], [W - 1, H - 1], (n_out, 2))
    out_b = rng.uniform([0, 0], [W - 1, H - 1], (n_out, 2))
    # epipolar-consistent outliers: the point of pixel u_a at half or twice its true depth
    z = sample_nearest(d_a, np.rint(out_a))[0].astype(np.float64)
    good = z > 0
    fac = np.where(rng.random(len(z)) < 0.5, 0.5, 2.0)
    p_b = transform_points(
        relative_pose(T_b, T_a), unproject_pixels(np.rint(out_a[good]), z[good] * fac[good], K)
    )
    line_b, zl = project_points(p_b, K)
    inb = (zl > 0) & (line_b[:, 0] >= 0) & (line_b[:, 0] < W) & (line_b[:, 1] >= 0) & (line_b[:, 1] < H)
    return {
        "T_a": T_a,
        "T_b": T_b,
        "d_a": d_a,
        "d_b": d_b,
        "uv_a": uv_a,
        "uv_b": uv_b,
        "out_a": out_a,
        "out_b": out_b,
        "line_a": np.rint(out_a[good])[inb],
        "line_b": line_b[inb],
    }


def _mixed(p: dict) -> tuple[Matches, np.ndarray]:
    ua = np.concatenate([p["uv_a"], p["out_a"]]).astype(np.float32)
    ub = np.concatenate([p["uv_b"], p["out_b"]]).astype(np.float32)
    is_inlier = np.arange(len(ua)) < len(p["uv_a"])
    score = np.linspace(1.0, 0.1, len(ua)).astype(np.float32)
    return Matches(ua, ub, score), is_inlier


def _kept(m_in: Matches, m_out: Matches) -> np.ndarray:
    """Boolean mask over m_in of the matches present in m_out (unique scores identify them)."""
    return np.isin(m_in.score, m_out.score)


@pytest.mark.parametrize("scales", [(1.0, 1.0), (1.1, 0.9), (0.9, 1.1), None])
def test_outliers_removed_inliers_kept(pair: dict, scales: tuple[float, float] | None) -> None:
    m, is_in = _mixed(pair)
    assert abs((~is_in).mean() - 0.3) < 0.01
    depths = (None, None)
    if scales is not None:
        rng = np.random.default_rng(1)
        noise = [np.exp(rng.normal(0, 0.03, pair[k].shape)).astype(np.float32) for k in ("d_a", "d_b")]
        depths = (pair["d_a"] * scales[0] * noise[0], pair["d_b"] * scales[1] * noise[1])
    out, st = verify_matches(m, K, K, pair["T_a"], pair["T_b"], *depths)
    kept = _kept(m, out)
    assert kept[is_in].mean() >= 0.95
    assert kept[~is_in].mean() <= 0.02
    assert st.n_in == len(m) and st.n_out == len(out) == kept.sum()
    assert st.n_in >= st.n_epipolar >= st.n_reprojection == st.n_out
    assert st.mode == "epipolar" and st.n_depth_skipped <= 2  # a noisy u_b may fall off the image
    assert out.uv_a.dtype == np.float32


def test_reprojection_catches_epipolar_consistent_outliers(pair: dict) -> None:
    ok = Matches(
        pair["uv_a"].astype(np.float32),
        pair["uv_b"].astype(np.float32),
        np.zeros(len(pair["uv_a"]), np.float32),
    )
    bad = Matches(
        pair["line_a"].astype(np.float32),
        pair["line_b"].astype(np.float32),
        np.ones(len(pair["line_a"]), np.float32),
    )
    assert len(bad) > 50
    _, st_no_depth = verify_matches(bad, K, K, pair["T_a"], pair["T_b"])
    assert st_no_depth.n_out >= 0.95 * len(bad)  # they lie on the epipolar line: invisible without depth
    d_a, d_b = pair["d_a"] * 1.1, pair["d_b"] * 0.9
    _, st_bad = verify_matches(bad, K, K, pair["T_a"], pair["T_b"], d_a, d_b)
    assert st_bad.n_out <= 0.1 * len(bad)
    _, st_ok = verify_matches(ok, K, K, pair["T_a"], pair["T_b"], d_a, d_b)
    assert st_ok.n_out >= 0.95 * len(ok)
    # one-way check: only depth_a given
    _, st_one = verify_matches(bad, K, K, pair["T_a"], pair["T_b"], d_a, None)
    assert st_one.n_out <= 0.1 * len(bad)


def test_invalid_depth_skips_or_drops(pair: dict) -> None:
    m, _ = _mixed(pair)
    zeros = np.zeros_like(pair["d_a"])
    _, st_epi = verify_matches(m, K, K, pair["T_a"], pair["T_b"])
    out, st = verify_matches(m, K, K, pair["T_a"], pair["T_b"], zeros, np.full_like(zeros, np.nan))
    assert st.n_out == st.n_epipolar == st_epi.n_out and st.n_depth_skipped == st.n_epipolar
    out, st = verify_matches(m, K, K, pair["T_a"], pair["T_b"], zeros, zeros, require_depth=True)
    assert st.n_out == 0 and out.uv_a.shape == (0, 2)
    # holes in depth_a only: those matches keep the b -> a verdict
    holes = pair["d_a"].copy()
    holes[:, : W // 2] = 0
    out, st = verify_matches(m, K, K, pair["T_a"], pair["T_b"], holes, pair["d_b"])
    assert 0 < st.n_depth_skipped < st.n_epipolar
    kept = _kept(m, out)
    assert kept[: len(pair["uv_a"])].mean() >= 0.95


def test_sampson_distance_exact_and_bounded(pair: dict) -> None:
    T_b_a = relative_pose(pair["T_b"], pair["T_a"])
    F = fundamental_from_poses(K, K, T_b_a)
    d_a, T_a, T_b = pair["d_a"], pair["T_a"], pair["T_b"]
    uv_a = np.array([[100.0, 80.0], [250.0, 200.0], [10.0, 10.0]])
    z = sample_nearest(d_a, uv_a)[0].astype(np.float64)
    uv_b, _ = project_points(transform_points(relative_pose(T_b, T_a), unproject_pixels(uv_a, z, K)), K)
    assert np.all(sampson_distance(F, uv_a, uv_b) < 1e-6)
    assert np.allclose(sampson_distance(7.0 * F, uv_a, uv_b + 3), sampson_distance(F, uv_a, uv_b + 3))
    # moving u_b 3 px across its epipolar line: Sampson <= point-line distance (3 px), and well above 0
    line = np.concatenate([uv_a, np.ones((3, 1))], axis=1) @ F.T
    nrm = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    s = sampson_distance(F, uv_a, uv_b + 3.0 * nrm)
    assert np.all(s <= 3.0 + 1e-6) and np.all(s > 1.0)


def test_pure_rotation_uses_infinite_homography() -> None:
    scene = default_room(1)
    c = np.array([0.2, 0.0, 0.3])
    T_a = look_at(c, c + np.array([0.0, 0.1, 1.0]))
    T_b = look_at(c, c + np.array([0.3, 0.0, 1.0]))
    d_a = scene.render(K, W, H, T_a)[1]
    d_b = scene.render(K, W, H, T_b)[1]
    rng = np.random.default_rng(3)
    uv_a, uv_b = exact_correspondences(scene, T_a, T_b, d_a, d_b, rng, 300)
    n_bad = 130
    ua = np.concatenate([uv_a, rng.uniform([0, 0], [W - 1, H - 1], (n_bad, 2))]).astype(np.float32)
    ub = np.concatenate([uv_b, rng.uniform([0, 0], [W - 1, H - 1], (n_bad, 2))]).astype(np.float32)
    m = Matches(ua, ub, np.arange(len(ua), dtype=np.float32))
    for depths in ((None, None), (d_a * 1.1, d_b * 0.9)):
        out, st = verify_matches(m, K, K, T_a, T_b, *depths)
        assert st.mode == "rotation"
        kept = _kept(m, out)
        assert kept[: len(uv_a)].mean() >= 0.98 and kept[len(uv_a) :].mean() <= 0.03


def test_transfer_segment_behind_camera_is_rejected() -> None:
    T_dst_src = make_pose(np.eye(3), np.array([0.0, 0.0, -5.0]))  # the destination is 5 m in front of src
    uv = np.array([[159.5, 119.5], [159.5, 119.5]])
    d = depth_interval_transfer_distance(uv, np.array([2.0, 6.0]), uv, K, K, T_dst_src, 0.25)
    assert np.isinf(d[0])  # z in [1.5, 2.5] m: entirely behind the destination camera
    assert d[1] < 1e-9  # z in [4.5, 7.5] m: crosses it; the clipped segment still passes through uv


def test_empty_and_bad_inputs(pair: dict) -> None:
    out, st = verify_matches(Matches.empty(), K, K, pair["T_a"], pair["T_b"], pair["d_a"], pair["d_b"])
    assert out.uv_a.shape == (0, 2) and out.uv_b.shape == (0, 2) and out.score.shape == (0,)
    assert (st.n_in, st.n_epipolar, st.n_reprojection, st.n_out) == (0, 0, 0, 0)
    m = Matches(np.zeros((3, 2), np.float32), np.zeros((2, 2), np.float32), np.zeros(3, np.float32))
    with pytest.raises(InvalidInputError):
        verify_matches(m, K, K, pair["T_a"], pair["T_b"])
    with pytest.raises(GeometryError):
        verify_matches(Matches.empty(), np.eye(2), K, pair["T_a"], pair["T_b"])
    with pytest.raises(GeometryError):
        verify_matches(Matches.empty(), K, K, np.full((4, 4), np.nan), pair["T_b"])
    with pytest.raises(InvalidInputError):
        verify_matches(Matches.empty(), K, K, pair["T_a"], pair["T_b"], epipolar_px=0.0)
    m1 = Matches(np.ones((1, 2), np.float32), np.ones((1, 2), np.float32), np.ones(1, np.float32))
    with pytest.raises(InvalidInputError):
        verify_matches(m1, K, K, pair["T_a"], pair["T_b"], np.zeros((2, 3, 4)))
