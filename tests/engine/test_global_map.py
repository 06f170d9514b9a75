"""Global map assembly: world-frame union on the exact analytic surface, confidence filter, voxel
downsampling against a brute-force reference, and the per-submap transform cache."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.bench.global_bench import analytic_submaps
from scarf_service.engine.global_map import (
    GlobalMapAssembler,
    PointCloud,
    SubmapPoints,
    confidence_filter,
    transform_cloud,
    voxel_downsample,
)
from scarf_service.errors import InvalidInputError

ERRS = [0.93, 1.06, 1.0, 0.95]


@pytest.fixture(scope="module")
def world() -> tuple:
    subs, seq = analytic_submaps(len(ERRS), scale_errors=ERRS)
    submaps = {s.submap_id: s for s in subs}
    poses = {s.submap_id: s.T_world_anchor for s in subs}
    truth = {s.submap_id: 1.0 / e for s, e in zip(subs, ERRS, strict=True)}
    return submaps, poses, truth, seq.scene


def test_points_land_on_the_surface(world: tuple) -> None:
    submaps, poses, truth, scene = world
    asm = GlobalMapAssembler()
    cloud = asm.assemble(submaps, poses, truth, confidence_percentile=0, voxel_size=None)
    assert len(cloud) == sum(len(s.points) for s in submaps.values())
    assert cloud.points.dtype == np.float32 and cloud.colors.dtype == np.uint8
    assert scene.distance_to_surface(cloud.points).max() < 1e-4
    # The wrong (unit) scales put the points off the surface: the check has teeth.
    wrong = GlobalMapAssembler().assemble(submaps, poses, dict.fromkeys(truth, 1.0), confidence_percentile=0,
                                          voxel_size=None)
    assert np.median(scene.distance_to_surface(wrong.points)) > 0.02
    # Voxelized: one point per occupied voxel, still on the surface (means of surface points in a voxel).
    # 2.3 cm voxels: no wall of the room lies on a voxel face, so float rounding cannot split a wall.
    v = 0.023
    vox = asm.assemble(submaps, poses, truth, confidence_percentile=0, voxel_size=v)
    occupied = len(np.unique(np.floor(cloud.points.astype(np.float64) / v).astype(np.int64), axis=0))
    assert abs(len(vox) - occupied) <= 1e-3 * occupied and len(vox) < len(cloud) / 2
    d = scene.distance_to_surface(vox.points)
    assert np.median(d) < 1e-4 and d.max() < v


def test_cache_retransforms_only_moved_submaps(world: tuple) -> None:
    submaps, poses, truth, _ = world
    ids = list(submaps)
    asm = GlobalMapAssembler()
    asm.assemble(submaps, poses, truth)
    assert asm.stats.transformed == ids and asm.stats.reused == []
    first = asm.assemble(submaps, poses, truth, voxel_size=None)
    assert asm.stats.transformed == [] and asm.stats.reused == ids
    moved = dict(poses)
    T = poses[ids[1]].copy()
    T[:3, 3] += [0.1, 0.0, -0.05]
    moved[ids[1]] = T
    rescaled = dict(truth)
    rescaled[ids[3]] = truth[ids[3]] * 1.01
    after = asm.assemble(submaps, moved, rescaled, voxel_size=None)
    assert asm.stats.transformed == [ids[1], ids[3]] and asm.stats.reused == [ids[0], ids[2]]
    fresh = GlobalMapAssembler().assemble(submaps, moved, rescaled, voxel_size=None)
    assert np.array_equal(after.points, fresh.points) and not np.array_equal(after.points, first.points)
    # The moved submap's points moved by exactly the translation; the others did not move.
    n0 = len(submaps[ids[0]].points)
    n1 = len(submaps[ids[1]].points)
    full_before = asm.world_cloud(submaps, poses, truth)
    full_after = asm.world_cloud(submaps, moved, truth)
    shift = full_after.points[n0:n0 + n1] - full_before.points[n0:n0 + n1]
    assert np.allclose(shift, [0.1, 0.0, -0.05], atol=1e-5)
    assert np.array_equal(full_after.points[:n0], full_before.points[:n0])
    # A submap that disappears leaves the cache.
    asm.assemble({k: submaps[k] for k in ids[:2]}, poses, truth)
    assert set(asm._cache) == set(ids[:2])


def test_plain_point_objects_are_enough(world: tuple) -> None:
    submaps, poses, truth, _ = world
    light = {k: SubmapPoints(s.points, s.colors, s.confidence) for k, s in submaps.items()}
    a = GlobalMapAssembler().assemble(light, poses, truth, confidence_percentile=0, voxel_size=0.05)
    b = GlobalMapAssembler().assemble(submaps, poses, truth, confidence_percentile=0, voxel_size=0.05)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.colors, b.colors)
    with pytest.raises(InvalidInputError, match="no pose"):
        GlobalMapAssembler().assemble(light, {}, truth)


def test_confidence_filter_percentile() -> None:
    n = 100
    conf = np.arange(n, dtype=np.float32)  # one zero, then 1..99
    cloud = PointCloud(np.zeros((n, 3), np.float32), np.zeros((n, 3), np.uint8), conf)
    out = confidence_filter(cloud, 25.0)
    thr = np.percentile(conf[1:], 25.0)
    assert np.array_equal(out.confidence, conf[conf > thr]) and out.confidence.min() > thr
    assert len(confidence_filter(cloud, 0.0)) == n
    with pytest.raises(InvalidInputError):
        confidence_filter(cloud, 100.0)


def test_voxel_downsample_exact_small() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.11, 0.0, 0.0], [0.19, 0.09, 0.05]], np.float32)
    col = np.array([[0, 0, 0], [200, 100, 40], [10, 20, 30], [30, 20, 10]], np.uint8)
    conf = np.array([1.0, 3.0, 2.0, 2.0], np.float32)
    out = voxel_downsample(PointCloud(pts, col, conf), 0.1)
    assert len(out) == 2
    np.testing.assert_allclose(out.points[0], [0.025, 0.01, 0.01], atol=1e-6)
    np.testing.assert_allclose(out.points[1], [0.15, 0.045, 0.025], atol=1e-6)
    assert out.colors.tolist() == [[150, 75, 30], [20, 20, 20]]
    assert out.confidence.tolist() == [4.0, 4.0]


def test_voxel_downsample_matches_bruteforce_reference() -> None:
    rng = np.random.default_rng(3)
    n = 20000
    pts = (rng.normal(size=(n, 3)) * [2.0, 0.5, 1.0] + [50.0, -3.0, 7.0]).astype(np.float32)
    col = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    conf = rng.uniform(0.1, 2.0, n).astype(np.float32)
    v = 0.1
    out = voxel_downsample(PointCloud(pts, col, conf), v)
    keys = np.floor(pts.astype(np.float64) / v).astype(np.int64)
    uk, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    w = conf.astype(np.float64)
    ws = np.bincount(inv, w)
    ref = np.stack([np.bincount(inv, w * pts[:, d]) for d in range(3)], 1) / ws[:, None]
    assert len(out) == len(uk)
    order = np.lexsort(np.floor(out.points.astype(np.float64) / v).T[::-1])
    np.testing.assert_allclose(out.points[order], ref, atol=2e-5)
    np.testing.assert_allclose(out.confidence[order], ws, rtol=1e-5)


def test_transform_cloud_and_errors() -> None:
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [1, 2, 3]
    p = np.array([[1.0, 0, 0]], np.float32)
    np.testing.assert_allclose(transform_cloud(p, T, 2.0), [[1, 4, 3]])
    with pytest.raises(InvalidInputError):
        transform_cloud(p, T, 0.0)
    with pytest.raises(InvalidInputError):
        voxel_downsample(PointCloud(p, np.zeros((1, 3), np.uint8), np.ones(1, np.float32)), -1.0)
    assert len(voxel_downsample(PointCloud.empty(), 0.1)) == 0


def test_confidence_filter_uniform_confidence_keeps_points() -> None:
    conf = np.array([0.0, 1.0, 1.0, 1.0], np.float32)
    cloud = PointCloud(np.zeros((4, 3), np.float32), np.zeros((4, 3), np.uint8), conf)
    assert confidence_filter(cloud, 25.0).confidence.tolist() == [1.0, 1.0, 1.0]


def test_voxel_mask_and_bounds_equal_filtering_first() -> None:
    rng = np.random.default_rng(5)
    n = 5000
    cloud = PointCloud(rng.uniform(-1, 1, (n, 3)).astype(np.float32),
                       rng.integers(0, 256, (n, 3), dtype=np.uint8), rng.uniform(0, 1, n).astype(np.float32))
    keep = cloud.confidence > 0.3
    a = voxel_downsample(confidence_filter(PointCloud(cloud.points, cloud.colors, cloud.confidence), 0), 0.2,
                         keep=keep, bounds=(np.full(3, -1.5), np.full(3, 1.5)))
    b = voxel_downsample(PointCloud(cloud.points[keep], cloud.colors[keep], cloud.confidence[keep]), 0.2)
    assert np.allclose(a.points, b.points, atol=1e-6) and np.array_equal(a.colors, b.colors)
    assert np.allclose(a.confidence, b.confidence, rtol=1e-6)


def test_new_point_array_is_retransformed(world: tuple) -> None:
    submaps, poses, truth, _ = world
    ids = list(submaps)
    light = {k: SubmapPoints(s.points, s.colors, s.confidence) for k, s in submaps.items()}
    asm = GlobalMapAssembler()
    asm.assemble(light, poses, truth)
    shifted = light[ids[0]].points + np.float32(0.5)
    light[ids[0]] = SubmapPoints(shifted, light[ids[0]].colors, light[ids[0]].confidence)
    cloud = asm.world_cloud(light, poses, truth)
    assert asm.stats.transformed == [ids[0]]
    np.testing.assert_allclose(cloud.points[: len(shifted)], transform_cloud(shifted, poses[ids[0]], truth[ids[0]]))
    asm.invalidate(ids[1])
    asm.world_cloud(light, poses, truth)
    assert asm.stats.transformed == [ids[1]]


@pytest.mark.parametrize("max_packed", [2**20, 8])
def test_voxel_grouping_fallbacks_give_identical_maps(max_packed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    # 2**20: voxel keys still pack but key|index does not (stable argsort); 8: no packing (lexsort rows)
    from scarf_service.engine import global_map

    rng = np.random.default_rng(11)
    n = 30000
    cloud = PointCloud((rng.normal(size=(n, 3)) * [1.0, 0.3, 0.6] + [-20.0, 4.0, 1.0]).astype(np.float32),
                       rng.integers(0, 256, (n, 3), dtype=np.uint8), rng.uniform(0, 2, n).astype(np.float32))
    keep = cloud.confidence > 0.2
    fast = voxel_downsample(cloud, 0.05, keep=keep)
    with monkeypatch.context() as m:
        m.setattr(global_map, "_MAX_PACKED", max_packed)
        slow = voxel_downsample(cloud, 0.05, keep=keep)
    assert np.array_equal(fast.points, slow.points) and np.array_equal(fast.colors, slow.colors)
    assert np.array_equal(fast.confidence, slow.confidence)
    # voxel-key order: the voxel indices of the output increase lexicographically (x, then y, then z)
    ijk = np.floor(fast.points.astype(np.float64) / 0.05).astype(np.int64)
    assert np.all(np.diff(np.lexsort(ijk.T[::-1])) == 1)
