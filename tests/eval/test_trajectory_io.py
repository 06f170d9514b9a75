"""TUM / EuRoC / 7-Scenes trajectory files: round trips, conventions and error messages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scarf_service.datasets.synthetic import layout_trajectory
from scarf_service.errors import InvalidInputError
from scarf_service.io.trajectory import (
    format_euroc,
    format_tum,
    parse_euroc,
    parse_tum,
    read_7scenes_poses,
    read_euroc,
    read_trajectory,
    read_tum,
    write_7scenes_poses,
    write_euroc,
    write_tum,
)


@pytest.fixture
def traj() -> tuple[np.ndarray, np.ndarray]:
    return 1403636579.763555555 + np.arange(25) * 0.05, layout_trajectory("room", 25)


def test_tum_round_trip(tmp_path: Path, traj: tuple[np.ndarray, np.ndarray]) -> None:
    ts, T = traj
    write_tum(tmp_path / "t.txt", ts, T)
    ts2, T2 = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(ts2, ts, rtol=0, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-8)
    _, T3 = read_trajectory(tmp_path / "t.txt")
    np.testing.assert_array_equal(T3, T2)
    _, T4 = parse_tum(format_tum(ts, T))
    np.testing.assert_allclose(T4, T, atol=1e-8)


def test_tum_convention_scalar_last() -> None:
    # 90° about z: q = [0, 0, sin 45°, cos 45°]
    ts, T = parse_tum("# comment\n\n1.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476  # tail\n")
    assert ts.tolist() == [1.5]
    np.testing.assert_allclose(T[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(T[0, :3, 3], [1, 2, 3])


@pytest.mark.parametrize(("text", "needle"), [
    ("0 0 0 0 0 0 0 1\n1 2 3\n", "line 2: expected 8"),
    ("# h\n0 0 0 0 0 0 0 1\n0 0 0 x 0 0 0 1\n", "line 3: not a number"),
    ("0 0 0 0 0 0 0 2\n", "line 1: quaternion is not unit"),
    ("0 0 0 nan 0 0 0 1\n", "line 1: non-finite"),
])
def test_tum_errors_name_the_line(text: str, needle: str) -> None:
    with pytest.raises(InvalidInputError, match=needle):
        parse_tum(text)


def test_euroc_round_trip_and_convention(tmp_path: Path, traj: tuple[np.ndarray, np.ndarray]) -> None:
    ts, T = traj
    write_euroc(tmp_path / "data.csv", ts, T)
    text = (tmp_path / "data.csv").read_text()
    assert text.startswith("#timestamp [ns]")
    ts2, T2 = read_euroc(tmp_path / "data.csv")
    np.testing.assert_allclose(ts2, ts, rtol=0, atol=5e-7)  # float64 resolution at 1.4e9 s
    np.testing.assert_allclose(T2, T, atol=1e-8)
    np.testing.assert_array_equal(read_trajectory(tmp_path / "data.csv")[1], T2)
    # w first, nanoseconds; extra ground-truth columns ignored
    ts3, T3 = parse_euroc("#timestamp [ns], p, p, p, qw, qx, qy, qz, v\n"
                          "1403636579763555584,1,2,3,0.7071067811865476,0,0,0.7071067811865476,9\n")
    assert ts3[0] == pytest.approx(1403636579.763555584, abs=1e-9)
    np.testing.assert_allclose(T3[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert format_euroc(ts[:1], T[:1]).count("\n") == 2
    with pytest.raises(InvalidInputError, match="line 2"):
        parse_euroc("#h\n1,2,3\n")


def test_7scenes_round_trip(tmp_path: Path, traj: tuple[np.ndarray, np.ndarray]) -> None:
    _, T = traj
    nums = np.arange(0, 75, 3)
    write_7scenes_poses(tmp_path, nums, T)
    ts, T2 = read_7scenes_poses(tmp_path)
    np.testing.assert_allclose(ts, nums / 30.0)
    np.testing.assert_allclose(T2, T, atol=1e-8)
    (tmp_path / "frame-000999.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n")
    with pytest.raises(InvalidInputError, match="line 3"):
        read_trajectory(tmp_path)
    with pytest.raises(InvalidInputError, match="not found"):
        read_tum(tmp_path / "missing.txt")
