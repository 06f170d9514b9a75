"""Synthetic worlds: exact depth, loops, seeds, layouts, loader options."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.datasets.base import Dataset, FrameRecord, travelled_distance
from scarf_service.datasets.loader import load_dataset, parse_source
from scarf_service.datasets.synthetic import SyntheticDataset, voxel_select
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.projection import backproject_depth
from scarf_service.geometry.se3 import transform_points


@pytest.fixture(scope="module")
def room() -> SyntheticDataset:
    ds = load_dataset("synthetic:room?frames=40&seed=3&width=160&height=120&depth=gt")
    assert isinstance(ds, SyntheticDataset)
    return ds


@pytest.mark.parametrize("layout", ["room", "corridor", "open"])
def test_backprojected_depth_lies_on_the_surface(layout: str) -> None:
    ds = load_dataset(f"synthetic:{layout}?frames=30&width=96&height=72")
    for i in (0, 17):
        f = ds.frame(i)
        assert f.image.shape == (72, 96, 3) and f.image.dtype == np.uint8
        assert f.depth is not None and f.depth.dtype == np.float32
        valid = f.depth > 0
        assert valid.mean() > 0.5
        p_cam = backproject_depth(f.depth, f.camera.K)[valid].astype(np.float64)
        p = transform_points(f.T_world_cam_gt, p_cam)
        d = ds.distance_to_surface(p)
        # float32 ray casting: exact up to ~1e-6 relative to the range
        assert np.max(d / f.depth[valid]) < 2e-5


def test_record_fields_and_protocol(room: SyntheticDataset) -> None:
    assert isinstance(room, Dataset)
    assert len(room) == 40
    f = room.frame(5)
    assert isinstance(f, FrameRecord)
    assert f.keyframe_id == "room-00005"
    assert f.timestamp == pytest.approx(0.5)
    assert f.camera.width == 160 and f.camera.height == 120
    np.testing.assert_array_equal(f.T_world_cam, f.T_world_cam_gt)
    np.testing.assert_array_equal(f.depth, f.depth_gt)
    assert len(list(iter(room))) == 40
    assert room.frame(-1).keyframe_id == "room-00039"
    with pytest.raises(InvalidInputError):
        room.frame(40)


def test_poses_are_rigid_and_the_loop_closes(room: SyntheticDataset) -> None:
    R = room.poses_gt[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    step = np.linalg.norm(np.diff(room.poses_gt[:, :3, 3], axis=0), axis=1)
    closing = np.linalg.norm(room.poses_gt[-1, :3, 3] - room.poses_gt[0, :3, 3])
    assert closing < 1.5 * step.max()  # the last frame is one step before the first: the start is revisited
    np.testing.assert_allclose(np.diff(room.timestamps), 0.1)


def test_seeds_reproduce_and_differ() -> None:
    a = load_dataset("synthetic:corridor?frames=20&seed=1&width=64&height=48").frame(4)
    b = load_dataset("synthetic:corridor", frames=20, seed=1, width=64, height=48).frame(4)
    c = load_dataset("synthetic:corridor?frames=20&seed=2&width=64&height=48").frame(4)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.depth, c.depth) or not np.array_equal(a.image, c.image)


def test_layout_scales() -> None:
    corridor = load_dataset("synthetic:corridor?width=32&height=24")
    assert travelled_distance(corridor.poses_gt)[-1] > 50.0  # 27 m out and back: 10 m chunks make sense
    assert len(corridor) > 500  # default: walking speed at 10 Hz
    open_ = load_dataset("synthetic:open?frames=40&width=80&height=60")
    med = np.array([np.median(open_.frame(i).depth[open_.frame(i).depth > 0]) for i in range(0, 40, 2)])
    assert med.max() > 20.0 and med.min() < 20.0  # open parts and near parts for adaptive keyframing
    sky = open_.frame(0).depth == 0
    assert sky.any()


def test_gt_surface_is_exact_and_voxelized(room: SyntheticDataset) -> None:
    g = room.gt_surface(max_views=10, subsample=2, voxel=0.05)
    assert g.dtype == np.float32 and g.shape[1] == 3 and len(g) > 1000
    assert room.distance_to_surface(g).max() < 1e-4
    assert len(g) < len(room.gt_surface(max_views=10, subsample=2, voxel=0.01))  # voxels thin it out
    s = room.world.sample_surface(2000, seed=0)
    assert room.distance_to_surface(s).max() < 1e-4


def test_voxel_select_keeps_original_points() -> None:
    p = np.array([[0.01, 0.01, 0.01], [0.015, 0.0, 0.0], [0.5, 0.5, 0.5]])
    np.testing.assert_array_equal(voxel_select(p, 0.1), p[[0, 2]])


def test_depth_modes_and_drift() -> None:
    gfm = load_dataset("synthetic:room?frames=12&width=64&height=48&depth=gfm&drift=0.05&seed=4")
    f = gfm.frame(7)
    assert f.confidence is not None and f.confidence.shape == f.depth.shape
    v = f.depth_gt > 0
    rel = np.abs(f.depth[v] / f.depth_gt[v] - 1)
    assert 0 < np.median(rel) < 0.3
    assert np.linalg.norm(f.T_world_cam[:3, 3] - f.T_world_cam_gt[:3, 3]) > 0
    np.testing.assert_array_equal(gfm.poses[0], gfm.poses_gt[0])
    none = load_dataset("synthetic:room?frames=12&width=64&height=48&depth=none")
    assert none.frame(0).depth is None and none.frame(0).depth_gt is not None


def test_bad_sources() -> None:
    assert parse_source("synthetic:room?frames=6&depth=gt&drift=0.5") == (
        "synthetic:room", {"frames": 6, "depth": "gt", "drift": 0.5})
    bad_sources = ("synthetic:moon", "synthetic:room?depth=lidar", "/no/such/folder", "",
                   "synthetic:room?colour=1")
    for bad in bad_sources:
        with pytest.raises(InvalidInputError):
            load_dataset(bad)


def test_to_engine_frame(room: SyntheticDataset) -> None:
    f = room.frame(2)
    e = f.to_engine_frame()
    assert e.keyframe_id == f.keyframe_id and e.timestamp == f.timestamp
    np.testing.assert_array_equal(e.K, f.camera.K)
    np.testing.assert_array_equal(e.T_world_cam, f.T_world_cam)
    assert e.depth is f.depth
