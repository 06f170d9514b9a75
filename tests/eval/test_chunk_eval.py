"""Chunk-wise evaluation: chunking by GT travel, per-chunk Sim(3) + ICP, global evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.synthetic import SyntheticDataset
from scarf_service.errors import InvalidInputError
from scarf_service.eval.chunks import align_trajectory, evaluate_chunks, evaluate_global, split_chunks
from scarf_service.eval.recon import backproject_frames, recon_metrics
from scarf_service.sim.drift import axis_angle_rotmat

pytestmark = pytest.mark.slow  # chunk alignment and ICP on a corridor scan


def _line(length: float, step: float = 0.1) -> np.ndarray:
    n = round(length / step) + 1
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.linspace(0.0, length, n)
    return T


@pytest.mark.parametrize(("length", "expected"), [
    (25.0, [10.0, 10.0, 5.0]), (22.0, [10.0, 12.0]), (20.0, [10.0, 10.0]), (8.0, [8.0])])
def test_split_chunks_by_gt_travel(length: float, expected: list[float]) -> None:
    chunks = split_chunks(_line(length), 10.0)
    assert [c.length_m for c in chunks] == pytest.approx(expected)
    frames = np.concatenate([c.frames for c in chunks])
    np.testing.assert_array_equal(frames, np.arange(len(_line(length))))  # a partition, in order
    if length == 25.0:
        assert chunks[1].frames[0] == 100 and chunks[2].frames[-1] == 250
    with pytest.raises(InvalidInputError):
        split_chunks(_line(5.0), 0.0)


def test_align_trajectory_collinear_fallback() -> None:
    Tg = _line(5.0, 0.5)
    R = axis_angle_rotmat(np.array([0.0, 1.0, 0.3]), np.array([0.4]))[0]
    Te = Tg.copy()
    Te[:, :3, :3] = R.T @ Tg[:, :3, :3]
    Te[:, :3, 3] = 0.5 * (Tg[:, :3, 3] @ R) + [1.0, 2.0, 3.0]
    S = align_trajectory(Te, Tg)  # centres are collinear: rotation comes from the orientations
    np.testing.assert_allclose(S.R, R, atol=1e-10)
    assert S.s == pytest.approx(2.0)
    np.testing.assert_allclose(S.apply(Te[:, :3, 3]), Tg[:, :3, 3], atol=1e-10)


@pytest.fixture(scope="module")
def corridor_scan() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ds = SyntheticDataset("corridor", frames=90, width=48, height=36, seed=0)
    D = np.stack([ds.world.render_depth(ds.camera.K, 48, 36, T) for T in ds.poses_gt])
    pts, fi = backproject_frames(D, ds.camera.K, ds.poses_gt)
    return ds.poses_gt, pts, fi


def _distort_per_chunk(Tg: np.ndarray, pts: np.ndarray, fi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every chunk of 10 m gets its own Sim(3) (poses and points move together)."""
    Te, Pe = Tg.copy(), pts.copy()
    rng = np.random.default_rng(0)
    for c in split_chunks(Tg, 10.0):
        R = axis_angle_rotmat(rng.normal(size=3), rng.uniform(0.1, 0.5, 1))[0]
        s, t = rng.uniform(0.7, 1.4), rng.normal(size=3)
        Te[c.frames, :3, :3] = R @ Tg[c.frames, :3, :3]
        Te[c.frames, :3, 3] = s * Tg[c.frames, :3, 3] @ R.T + t
        m = np.isin(fi, c.frames)
        Pe[m] = s * pts[m] @ R.T + t
    return Te, Pe


def test_chunk_alignment_recovers_per_chunk_drift(corridor_scan: tuple[np.ndarray, ...]) -> None:
    Tg, pts, fi = corridor_scan
    Te, Pe = _distort_per_chunk(Tg, pts, fi)
    ev = evaluate_chunks(Pe, fi, Te, Tg, pts, gt_frame_index=fi, voxel=None, icp=False)
    assert len(ev.chunks) == 6  # ≈ 58 m loop -> five of 10 m and one of ≈ 8 m
    for c in ev.chunks:
        assert c.metrics.precision == 1.0 and c.metrics.recall == 1.0
        assert c.metrics.error < 1e-6
    assert ev.mean["precision"] == 1.0 and ev.mean["error"] < 1e-6
    assert ev.global_result is not None and ev.global_result.precision < 0.5  # one Sim(3) cannot fit all
    d = ev.to_dict()
    assert len(d["chunks"]) == 6 and d["mean"]["f1"] == 1.0


def test_icp_removes_a_small_point_offset(corridor_scan: tuple[np.ndarray, ...]) -> None:
    Tg, pts, fi = corridor_scan
    shifted = pts + np.array([0.0, 0.02, -0.015])  # 2.5 cm off: points only, poses exact
    raw = evaluate_chunks(shifted, fi, Tg, Tg, pts, gt_frame_index=fi, voxel=0.05, icp=False,
                          include_global=False)
    fixed = evaluate_chunks(shifted, fi, Tg, Tg, pts, gt_frame_index=fi, voxel=0.05, icp=True,
                            icp_max_distance=0.05, include_global=False)
    assert raw.mean["error"] > 0.015
    assert fixed.mean["error"] < 0.5 * raw.mean["error"]
    assert fixed.mean["precision"] > raw.mean["precision"]
    res, S = evaluate_global(shifted, Tg, Tg, pts, voxel=0.05, icp=True)
    assert S.s == pytest.approx(1.0) and res.error < 0.5 * raw.mean["error"]


def test_bbox_crop_when_no_gt_frame_index(corridor_scan: tuple[np.ndarray, ...]) -> None:
    Tg, pts, fi = corridor_scan
    ev = evaluate_chunks(pts, fi, Tg, Tg, pts, voxel=None, icp=False, include_global=False)
    assert ev.mean["precision"] == 1.0
    # the crop keeps GT near the chunk only (in a loop, also what other chunks saw in that box)
    c0 = ev.chunks[0]
    uncropped = recon_metrics(pts[np.isin(fi, c0.chunk.frames)], pts, voxel=None)
    assert c0.metrics.n_gt < len(pts) and c0.metrics.recall > uncropped.recall
    with pytest.raises(InvalidInputError):
        evaluate_chunks(pts, fi[:-1], Tg, Tg, pts)
