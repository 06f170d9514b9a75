"""Point fusion on exact geometry: the analytic room and fronto-parallel planes."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.bench.fusion_bench import make_submap
from scarf_service.engine.fusion import FusedPoints, backproject_frames, fuse_frames, stack_frames
from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.se3 import invert_pose, make_pose


@pytest.fixture(scope="module")
def room() -> tuple:
    """Six 160x120 orbit views (12 deg apart) of the analytic room, 1 cm depth noise."""
    sub = make_submap(n_frames=6, width=160, height=120, noise_m=0.01, seed=1)
    return sub, sub.arrays()


def _plane_frames(n: int, shifts: list[np.ndarray], z: list[float], h: int = 10, w: int = 12, f: float = 100.0
                  ) -> tuple:
    """Frames looking down +z at the plane z = 2 m, camera centres ``shifts[i]`` (m)."""
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    T = np.stack([make_pose(np.eye(3), s) for s in shifts])
    depth = np.stack([np.full((h, w), zi, np.float32) for zi in z])
    valid = np.ones((n, h, w), bool)
    conf = np.ones((n, h, w), np.float32)
    colors = np.zeros((n, h, w, 3), np.uint8)
    return depth, valid, conf, colors, np.repeat(K[None], n, 0), T


def _check_index(out: FusedPoints, valid: np.ndarray) -> None:
    pix = out.pixel_index
    assert pix.dtype == np.int32 and pix.shape == valid.shape
    assert np.all(pix[~valid] == -1)
    assert np.all((pix[valid] >= 0) & (pix[valid] < out.n_points))
    assert np.array_equal(np.unique(pix[valid]), np.arange(out.n_points))  # every point has a pixel
    for i in range(len(pix)):  # at most one pixel per frame in every point
        ids = pix[i][valid[i]]
        assert len(np.unique(ids)) == len(ids)


def test_fusion_reduces_points_and_not_accuracy(room: tuple) -> None:
    sub, args = room
    fused = fuse_frames(*args)
    stacked = fuse_frames(*args, enabled=False)
    assert stacked.n_points == stacked.n_input == int(sub.valid.sum())
    assert fused.n_input == stacked.n_input
    assert fused.fused_fraction >= 0.30
    assert fused.fused_fraction == pytest.approx(1 - fused.n_points / fused.n_input)
    err_fused = sub.scene.distance_to_surface(fused.points).mean()
    err_stacked = sub.scene.distance_to_surface(stacked.points).mean()
    assert err_fused <= err_stacked
    assert fused.points.dtype == np.float32 and fused.colors.dtype == np.uint8
    assert fused.confidence.dtype == np.float32
    assert fused.confidence.sum() == pytest.approx(float(sub.confidence[sub.valid].sum()), rel=1e-4)


def test_pixel_index_is_consistent_and_points_are_weighted_means(room: tuple) -> None:
    sub, args = room
    for k in (1, 2):
        out = fuse_frames(*args, neighbours=k)
        _check_index(out, sub.valid)
        ids = out.pixel_index[sub.valid]
        c = sub.confidence[sub.valid].astype(np.float64)
        world = backproject_frames(sub.depth, sub.valid, sub.K, sub.T_world_cam)[sub.valid]
        wsum = np.bincount(ids, c, out.n_points)
        np.testing.assert_allclose(out.confidence, wsum, rtol=1e-5)
        for a in range(3):
            mean = np.bincount(ids, c * world[:, a], out.n_points) / wsum
            np.testing.assert_allclose(out.points[:, a], mean, atol=2e-5)
            cmean = np.bincount(ids, c * sub.colors[sub.valid][:, a], out.n_points) / wsum
            assert np.abs(out.colors[:, a].astype(float) - cmean).max() <= 0.5 + 1e-3


def test_neighbours_fuse_at_least_as_much(room: tuple) -> None:
    _, args = room
    fractions = [fuse_frames(*args, neighbours=k).fused_fraction for k in (1, 2, 3)]
    assert fractions[0] <= fractions[1] <= fractions[2]


def _reference_owner(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T: np.ndarray, thr: float
                     ) -> np.ndarray:
    """Loop-based reference of the i -> i-1 rule (small images only)."""
    N, h, w = depth.shape
    pix = np.full((N, h, w), -1, np.int64)
    n_points = 0
    for i in range(N):
        cand: dict[tuple[int, int], tuple[float, int]] = {}
        src = [(v, u) for v in range(h) for u in range(w) if valid[i, v, u]]
        if i > 0:
            T_ji = invert_pose(T[i - 1]) @ T[i]
            for s, (v, u) in enumerate(src):
                z = float(depth[i, v, u])
                p = np.array([(u - K[i, 0, 2]) / K[i, 0, 0] * z, (v - K[i, 1, 2]) / K[i, 1, 1] * z, z])
                q = T_ji[:3, :3] @ p + T_ji[:3, 3]
                if q[2] <= 1e-6:
                    continue
                uu = int(np.rint(K[i - 1, 0, 0] * q[0] / q[2] + K[i - 1, 0, 2]))
                vv = int(np.rint(K[i - 1, 1, 1] * q[1] / q[2] + K[i - 1, 1, 2]))
                if not (0 <= uu < w and 0 <= vv < h) or not valid[i - 1, vv, uu]:
                    continue
                diff = abs(q[2] - float(depth[i - 1, vv, uu]))
                if diff <= thr and ((vv, uu) not in cand or diff < cand[(vv, uu)][0]):
                    cand[(vv, uu)] = (diff, s)
        winners = {s: pix[i - 1, vv, uu] for (vv, uu), (_, s) in cand.items()}
        for s, (v, u) in enumerate(src):
            if s in winners:
                pix[i, v, u] = winners[s]
            else:
                pix[i, v, u] = n_points
                n_points += 1
    return pix


def test_one_source_per_target_keeps_the_closest_in_depth() -> None:
    # frame 1 is 1 m closer to the plane: ~2x2 of its pixels land on each pixel of frame 0
    rng = np.random.default_rng(0)
    depth, valid, conf, colors, K, T = _plane_frames(2, [np.zeros(3), np.array([0.0, 0.0, 1.0])], [2.0, 1.0])
    depth = depth + rng.uniform(-0.02, 0.02, depth.shape).astype(np.float32)
    valid[0, 0, 0] = False
    out = fuse_frames(depth, valid, conf, colors, K, T, threshold=0.05)
    _check_index(out, valid)
    ref = _reference_owner(depth, valid, K, T, 0.05)
    assert np.array_equal(out.pixel_index, ref)
    n_fused = int(valid[1].sum()) - (out.n_points - int(valid[0].sum()))
    assert 0 < n_fused <= int(valid[0].sum())  # several sources competed, at most one per target won


def test_reference_agreement_on_the_room() -> None:
    sub = make_submap(n_frames=3, width=24, height=18, noise_m=0.01, arc_deg=10.0, seed=4)
    out = fuse_frames(*sub.arrays())
    ref = _reference_owner(sub.depth, sub.valid, sub.K, sub.T_world_cam, 0.05)
    assert np.array_equal(out.pixel_index, ref)
    assert out.fused_fraction > 0.3


def test_chains_merge_transitively() -> None:
    # 0.02 m sideways at 2 m depth with f = 100 px is exactly one pixel per frame
    shifts = [np.array([0.02 * i, 0.0, 0.0]) for i in range(3)]
    depth, valid, conf, colors, K, T = _plane_frames(3, shifts, [2.0, 2.0, 2.0])
    conf[1] = 2.0
    conf[2] = 3.0
    out = fuse_frames(depth, valid, conf, colors, K, T)
    h, w = depth.shape[1:]
    assert out.n_points == h * w + 2 * h  # each later frame adds one new column
    # the interior pixel (v, u) of frame 0 holds frame 1's (v, u-1) and frame 2's (v, u-2)
    p = out.pixel_index[0, 4, 5]
    assert out.pixel_index[1, 4, 4] == p and out.pixel_index[2, 4, 3] == p
    assert out.confidence[p] == pytest.approx(6.0)
    world = backproject_frames(depth, valid, K, T)
    expected = (1 * world[0, 4, 5] + 2 * world[1, 4, 4] + 3 * world[2, 4, 3]) / 6
    np.testing.assert_allclose(out.points[p], expected, atol=1e-6)


def test_second_neighbour_bridges_an_invalid_frame() -> None:
    shifts = [np.array([0.02 * i, 0.0, 0.0]) for i in range(3)]
    depth, valid, conf, colors, K, T = _plane_frames(3, shifts, [2.0, 2.0, 2.0])
    valid[1, :, :6] = False  # the part of frame 1 that frame 2's left half lands on
    h, w = depth.shape[1:]
    one = fuse_frames(depth, valid, conf, colors, K, T, neighbours=1)
    two = fuse_frames(depth, valid, conf, colors, K, T, neighbours=2)
    _check_index(two, valid)
    assert two.n_points < one.n_points
    # frame 2's pixel (v, u) lands on frame 1's (v, u + 1) and frame 0's (v, u + 2)
    assert one.pixel_index[2, 3, 2] != one.pixel_index[0, 3, 4]
    assert two.pixel_index[2, 3, 2] == two.pixel_index[0, 3, 4]
    assert two.pixel_index[2, 3, 8] == two.pixel_index[1, 3, 9] == two.pixel_index[0, 3, 10]
    assert two.n_points == h * w + 2 * h  # the same as with frame 1 fully valid


def test_depth_disagreement_beyond_threshold_is_not_fused() -> None:
    shifts = [np.array([0.02 * i, 0.0, 0.0]) for i in range(2)]
    depth, valid, conf, colors, K, T = _plane_frames(2, shifts, [2.0, 2.1])
    out = fuse_frames(depth, valid, conf, colors, K, T, threshold=0.05)
    assert out.n_points == out.n_input and out.fused_fraction == 0.0
    out = fuse_frames(depth, valid, conf, colors, K, T, threshold=0.2)
    assert out.fused_fraction > 0.3


def test_disabled_fusion_keeps_every_valid_pixel(room: tuple) -> None:
    sub, args = room
    a = fuse_frames(*args, enabled=False)
    b = stack_frames(*args)
    assert a.n_points == b.n_points == int(sub.valid.sum()) and a.fused_fraction == 0.0
    _check_index(a, sub.valid)
    world = backproject_frames(sub.depth, sub.valid, sub.K, sub.T_world_cam)
    np.testing.assert_allclose(a.points, world[sub.valid], atol=1e-6)
    assert np.array_equal(a.colors, sub.colors[sub.valid])
    assert np.array_equal(a.confidence, sub.confidence[sub.valid])


def test_invalid_input_is_refused(room: tuple) -> None:
    _, (depth, valid, conf, colors, K, T) = room
    with pytest.raises(InvalidInputError):
        fuse_frames(depth[0], valid[0], conf[0], colors[0], K[0], T[0])
    with pytest.raises(InvalidInputError):
        fuse_frames(depth, valid.astype(np.uint8), conf, colors, K, T)
    bad_T = T.copy()
    bad_T[2, 0, 3] = np.inf
    with pytest.raises(GeometryError):
        fuse_frames(depth, valid, conf, colors, K, bad_T)
    bad_conf = conf.copy()
    bad_conf[valid] = -1.0
    with pytest.raises(InvalidInputError):
        fuse_frames(depth, valid, bad_conf, colors, K, T)
    bad_conf[valid] = np.nan
    with pytest.raises(InvalidInputError):
        stack_frames(depth, valid, bad_conf, colors, K, T)
    bad_depth = depth.copy()
    bad_depth[valid] = 0.0
    with pytest.raises(InvalidInputError):
        fuse_frames(bad_depth, valid, conf, colors, K, T)
    with pytest.raises(InvalidInputError):
        fuse_frames(depth, valid, conf, colors, K, T, threshold=0.0)
    with pytest.raises(InvalidInputError):
        fuse_frames(depth, valid, conf, colors, K, T, neighbours=0)


def test_zero_confidence_still_gives_finite_means() -> None:
    shifts = [np.array([0.02 * i, 0.0, 0.0]) for i in range(2)]
    depth, valid, conf, colors, K, T = _plane_frames(2, shifts, [2.0, 2.0])
    conf[:] = 0.0
    out = fuse_frames(depth, valid, conf, colors, K, T)
    assert out.fused_fraction > 0.3 and np.all(np.isfinite(out.points))


def test_empty_input() -> None:
    depth, valid, conf, colors, K, T = _plane_frames(2, [np.zeros(3), np.zeros(3)], [2.0, 2.0])
    valid[:] = False
    out = fuse_frames(depth, valid, conf, colors, K, T)
    assert out.n_points == 0 and out.n_input == 0 and out.fused_fraction == 0.0
    assert out.points.shape == (0, 3) and np.all(out.pixel_index == -1)


# --- The optimized fusion against the straightforward implementation it replaced -------------------

def _ref_pixel_transform(M: np.ndarray, K: np.ndarray, z: np.ndarray, idx: np.ndarray, h: int, w: int) -> list:
    ru = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    rv = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    out = []
    for r in range(3):
        g = (M[r, 0] * ru).astype(np.float32)[None, :] + (M[r, 1] * rv + M[r, 2]).astype(np.float32)[:, None]
        out.append(np.take(g.reshape(-1), idx) * z + np.float32(M[r, 3]))
    return out


def _ref_match(proj: list, depth_j: np.ndarray, index_j: np.ndarray, h: int, w: int, thr: float,
               taken: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    a, b, qz = proj
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.float32(1.0) / qz
        u, v = a * iz, b * iz
        sel = np.flatnonzero((u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5) & (qz > 1e-6))
    tgt = (np.rint(v[sel]) * np.float32(w) + np.rint(u[sel])).astype(np.int64)
    tp = index_j[tgt]
    diff = np.abs(qz[sel] - depth_j[tgt])
    ok = (tp >= 0) & (diff <= thr)
    if taken is not None:
        ok &= ~taken[np.maximum(tp, 0)]
    src, tgt, tp, diff = sel[ok], tgt[ok], tp[ok], diff[ok]
    key = (np.minimum(diff * np.float32(1e6), float(np.iinfo(np.int32).max)).astype(np.int64) << 32) | src
    best = np.full(h * w, np.iinfo(np.int64).max)
    np.minimum.at(best, tgt, key)
    win = best[tgt] == key
    return src[win], tp[win]


def _reference_fuse(depth: np.ndarray, valid: np.ndarray, conf: np.ndarray, colors: np.ndarray, K: np.ndarray,
                    T: np.ndarray, threshold: float = 0.05, neighbours: int = 1) -> tuple:
    """Per frame: project, match, then one ``np.add.at`` over all pixels (the pre-optimization code)."""
    N, h, w = depth.shape
    hw = h * w
    d_flat, c_flat = depth.reshape(N, hw), conf.reshape(N, hw)
    col = colors.reshape(N, hw, 3)
    pixel_index = np.full((N, hw), -1, np.int32)
    owners, weighted = [], []
    T_cw = invert_pose(T)
    origin = T[:, :3, 3].mean(axis=0)
    T_local = T.copy()
    T_local[:, :3, 3] -= origin
    n_points = 0
    for i in range(N):
        idx = np.flatnonzero(valid[i].reshape(-1))
        if len(idx) == 0:
            continue
        z, ci = d_flat[i][idx], np.maximum(c_flat[i][idx], np.float32(1e-6))
        owner = np.full(len(idx), -1, np.int64)
        taken = None
        for j in range(i - 1, max(-1, i - 1 - neighbours), -1):
            rem = np.arange(len(idx)) if j == i - 1 else np.flatnonzero(owner < 0)
            proj = _ref_pixel_transform(K[j] @ (T_cw[j] @ T[i])[:3], K[i], z[rem], idx[rem], h, w)
            src, tp = _ref_match(proj, d_flat[j], pixel_index[j], h, w, threshold, taken)
            owner[rem[src]] = tp
            if neighbours > 1:
                taken = np.zeros(int(valid.sum()), bool) if taken is None else taken
                taken[tp] = True
        new = np.flatnonzero(owner < 0)
        owner[new] = np.arange(n_points, n_points + len(new))
        n_points += len(new)
        pixel_index[i, idx] = owner
        owners.append(owner)
        xyz = _ref_pixel_transform(T_local[i][:3], K[i], z, idx, h, w)
        weighted.append(np.stack([*(v * ci for v in xyz), *(col[i][idx, k] * ci for k in range(3)), ci]))
    sums = np.zeros((7, n_points), np.float32)
    if owners:
        o, wt = np.concatenate(owners), np.concatenate(weighted, axis=1)
        for k in range(7):
            np.add.at(sums[k], o, wt[k])
    inv = np.float32(1.0) / sums[6]
    points = (sums[:3] * inv).T + origin.astype(np.float32)
    colors_out = np.rint(sums[3:6] * inv).T.astype(np.uint8)
    return pixel_index.reshape(N, h, w), points.astype(np.float32), colors_out, sums[6]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_optimized_fusion_equals_reference_implementation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sub = make_submap(n_frames=5, width=[61, 96, 80][seed], height=[47, 72, 60][seed], noise_m=0.005 + 0.01 * seed,
                      arc_deg=40.0, seed=seed)
    depth, valid, conf, colors, K, T = sub.arrays()
    valid = valid & (rng.random(valid.shape) > [0.0, 0.3, 0.6][seed])  # dense, sparse and very sparse
    conf = np.where(rng.random(conf.shape) < 0.05, 0.0, conf).astype(np.float32)  # some zero weights
    if seed == 2:
        valid[2] = False  # an empty frame in the middle
    for k in (1, 2, 3):
        thr = 0.03 + 0.02 * seed
        out = fuse_frames(depth, valid, conf, colors, K, T, threshold=thr, neighbours=k)
        pix, pts, col, cf = _reference_fuse(depth, valid, conf, colors, K, T, thr, k)
        assert np.array_equal(out.pixel_index, pix)
        assert np.array_equal(out.colors, col) and np.array_equal(out.confidence, cf)
        np.testing.assert_array_equal(out.points, pts)
        assert out.points.flags.c_contiguous and out.colors.flags.c_contiguous


@pytest.mark.slow  # the reference at 504x378: 2-5 s
def test_benchmark_submap_fuses_as_the_reference_and_workspaces_do_not_leak() -> None:
    """The fusion benchmark's 6-frame 504x378 submap: the same points as the pre-optimization code; fusing
    another size in between (the per-thread workspace is remade) and again changes nothing."""
    sub = make_submap()
    args = sub.arrays()
    first = fuse_frames(*args)
    pix, pts, col, cf = _reference_fuse(*args)
    assert np.array_equal(first.pixel_index, pix) and np.array_equal(first.colors, col)
    np.testing.assert_allclose(first.points, pts, rtol=0, atol=1e-6)
    np.testing.assert_allclose(first.confidence, cf, rtol=1e-6)
    small = make_submap(n_frames=3, width=64, height=48)
    fuse_frames(*small.arrays())
    again = fuse_frames(*args)
    for name in ("points", "colors", "confidence", "pixel_index"):
        assert np.array_equal(getattr(again, name), getattr(first, name)), name
    assert again.points is not first.points and not np.shares_memory(again.points, first.points)
