"""ROS 1 and ROS 2 bags (sqlite3 and MCAP) written with `rosbags` from synthetic frames, read back as datasets."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("rosbags")

from scarf_service.datasets.loader import load_dataset
from scarf_service.datasets.rosbag import _Stamped, associate, interpolate_pose
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import make_pose, quat_to_rotmat
from tests.datasets.rosbag_support import T0, frames, write_ros1_bag, write_ros2_bag

SMALL = "synthetic:room?frames=5&seed=1&width=64&height=48"


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_ros2_bag_with_tf_poses_reads_back_the_frames(tmp_path: Path, storage: str) -> None:
    recs = frames(SMALL)
    bag = write_ros2_bag(tmp_path / f"run-{storage}", recs, storage)
    ds = load_dataset(str(bag))
    assert len(ds) == len(recs) and ds.pose_source == "tf world -> camera_optical"  # type: ignore[attr-defined]
    for i, ref in enumerate(recs):
        f = ds.frame(i)
        assert f.keyframe_id == f"kf-{i:06d}" and f.timestamp == pytest.approx(T0 + ref.timestamp, abs=1e-6)
        assert np.allclose(f.T_world_cam, ref.T_world_cam, atol=1e-6)  # through world -> odom -> camera_optical
        assert np.array_equal(f.image, ref.image)  # raw bgr8 back to RGB
        assert f.depth is not None and ref.depth is not None
        assert np.allclose(f.depth, np.round(ref.depth * 1000) / 1000, atol=1e-6)  # 16UC1 millimetres
        assert (f.camera.fx, f.camera.cx, f.camera.model) == (ref.camera.fx, ref.camera.cx, "pinhole")
    # topics by name, depth left out, a subset of frames
    ds = load_dataset(f"{bag}?image=/camera/image_raw&depth=none&pose=tf&world_frame=odom&stride=2")
    assert len(ds) == 3 and ds.frame(1).depth is None and ds.frame(1).keyframe_id == "kf-000002"
    assert np.allclose(ds.frame(0).T_world_cam[:3, 3], recs[0].T_world_cam[:3, 3] - [0.5, -0.25, 0.1], atol=1e-6)


def test_ros2_sqlite_bag_with_a_pose_topic_and_png_images(tmp_path: Path) -> None:
    recs = frames(SMALL)
    bag = write_ros2_bag(tmp_path / "run", recs, "sqlite3", poses="topic")
    assert (bag / "run.db3").is_file()
    ds = load_dataset(str(bag / "run.db3"))  # the storage file names its bag folder too
    assert len(ds) == len(recs) and ds.pose_source == "topic /slam/pose"  # type: ignore[attr-defined]
    for i, ref in enumerate(recs):
        f = ds.frame(i)
        assert np.allclose(f.T_world_cam, ref.T_world_cam, atol=1e-6) and np.array_equal(f.image, ref.image)
        assert f.depth is not None  # the depth topic found by its encoding, next to the colour one


def test_ros1_bag_with_odometry_in_ros_axes(tmp_path: Path) -> None:
    recs = frames(SMALL)
    bag = write_ros1_bag(tmp_path / "run.bag", recs)
    ds = load_dataset(f"{bag}?axes=ros")
    assert len(ds) == len(recs)
    for i, ref in enumerate(recs):
        f = ds.frame(i)
        assert np.allclose(f.T_world_cam, ref.T_world_cam, atol=1e-6)  # body frame turned into the optical one
        assert np.array_equal(f.image, _jpeg_roundtrip(ref.image))  # the JPEG as written
        assert f.depth is not None and np.allclose(f.depth, ref.depth, atol=1e-6)  # 32FC1 metres
    # read as OpenCV axes (the default), the same bag gives other camera orientations, the same centres
    f0 = load_dataset(str(bag)).frame(0)
    assert np.allclose(f0.T_world_cam[:3, 3], recs[0].T_world_cam[:3, 3]) and not np.allclose(
        f0.T_world_cam[:3, :3], recs[0].T_world_cam[:3, :3])


def _jpeg_roundtrip(img: np.ndarray) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))


def test_bad_options_and_missing_topics_are_named(tmp_path: Path) -> None:
    bag = write_ros1_bag(tmp_path / "run.bag", frames(SMALL))
    with pytest.raises(InvalidInputError, match="no topic '/nope'"):
        load_dataset(f"{bag}?image=/nope")
    with pytest.raises(InvalidInputError, match="is sensor_msgs/msg/CameraInfo"):
        load_dataset(f"{bag}?image=/cam/info")
    with pytest.raises(InvalidInputError, match="unknown option"):
        load_dataset(f"{bag}?colour=1")
    with pytest.raises(InvalidInputError, match="axes"):
        load_dataset(f"{bag}?axes=enu")


def test_association_interpolates_between_poses_and_takes_the_nearest_within_tolerance() -> None:
    t = np.array([0.0, 1.0, 3.0])
    T = np.stack([make_pose(np.eye(3), np.array([x, 0.0, 0.0])) for x in (0.0, 1.0, 3.0)])
    half_turn = quat_to_rotmat(np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]))  # 90 deg about z
    T[1, :3, :3] = half_turn
    out = associate(np.array([0.25, 1.0, 2.0, 3.005, 3.5, -0.01]), _Stamped(t, T), tolerance=0.02, max_gap=1.5)
    assert out[0] is not None and np.allclose(out[0][:3, 3], [0.25, 0, 0])
    eighth = quat_to_rotmat(np.array([0.0, 0.0, np.sin(np.pi / 16), np.cos(np.pi / 16)]))  # a quarter of 90 deg
    assert np.allclose(out[0][:3, :3], eighth)
    assert out[1] is not None and np.allclose(out[1], T[1])  # exact stamp
    assert out[2] is None  # between poses 2 s apart (> max_gap), 1 s from the nearest (> tolerance)
    assert out[3] is not None and np.allclose(out[3], T[2])  # after the last pose, within tolerance: the nearest
    assert out[4] is None
    assert out[5] is not None and np.allclose(out[5], T[0])
    mid = interpolate_pose(T[0], T[1], 0.5)
    assert np.isclose(np.linalg.det(mid[:3, :3]), 1.0)
