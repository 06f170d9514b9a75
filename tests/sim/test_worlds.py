"""The held-out worlds' own ray caster (``bench.worlds``): exact depth, determinism, documented ranges."""

from __future__ import annotations

import numpy as np
import pytest

from scarf_service.bench.worlds import (
    KINDS,
    Prim,
    Scene,
    box,
    horizontal_rect,
    look_at,
    make_world,
    render,
    texture_strength_for,
)
from scarf_service.geometry.camera import Camera

CAM = Camera("pinhole", 41, 31, 30.0, 30.0, 20.0, 15.0)


def _dirs(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    return (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy


def test_inside_room_depth_is_analytic() -> None:
    room = Prim(np.zeros(3), np.eye(3), np.array([2.0, 1.5, 3.0]), np.full(3, 0.5), inside=True)
    img, depth = render(Scene([room], 1.0), CAM, np.eye(4))
    dx, dy = _dirs(CAM)
    with np.errstate(divide="ignore"):
        expect = np.minimum(3.0, np.minimum(2.0 / np.abs(dx), 1.5 / np.abs(dy)))
    np.testing.assert_allclose(depth, expect, rtol=1e-5)
    assert img.shape == (31, 41, 3) and img.dtype == np.uint8


def test_boxes_and_plane_depth_are_analytic() -> None:
    near = box((0.0, 0.0, 2.0), (1.0, 1.0, 1.0))
    _, depth = render(Scene([near], 1.0), CAM, np.eye(4))
    dx, dy = _dirs(CAM)
    front = (np.abs(dx * 1.5) <= 0.5) & (np.abs(dy * 1.5) <= 0.5)
    np.testing.assert_allclose(depth[front], 1.5, rtol=1e-6)  # the front face z = 1.5
    assert np.all(depth[~front & (np.abs(dx) > 0.5 / 1.5) & (np.abs(dx) > 0.5 / 2.5)] == 0)  # sky beside it
    diamond = box((0.0, 0.0, 3.0), (1.0, 1.0, 1.0), yaw=np.pi / 4)  # a vertical edge toward the camera
    _, depth = render(Scene([diamond], 1.0), CAM, np.eye(4))
    assert depth[15, 20] == pytest.approx(3.0 - 0.5 * np.sqrt(2.0), rel=1e-6)
    floor = horizontal_rect((0.0, 0.0, 0.0), 20.0, 20.0)
    T = look_at(np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 2.0]))
    _, depth = render(Scene([floor], 1.0), CAM, T)
    assert depth[15, 20] == pytest.approx(np.sqrt(5.0), rel=1e-6)
    # every floor pixel: camera height 1 over the ray's downward component (per unit z-depth)
    R = T[:3, :3]
    dc = np.stack([dx, dy, np.ones_like(dx)], -1)
    down = dc @ R.T
    expect = np.where(down[..., 1] > 1e-9, 1.0 / np.maximum(down[..., 1], 1e-9), 0.0)
    hit = depth > 0
    np.testing.assert_allclose(depth[hit], expect[hit], rtol=1e-5)


def test_render_is_deterministic_per_seed() -> None:
    a = make_world("room", 3, frames=3, width=64, height=48)
    b = make_world("room", 3, frames=3, width=64, height=48)
    c = make_world("room", 4, frames=3, width=64, height=48)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa.image, fb.image)
        np.testing.assert_array_equal(fa.depth_gt, fb.depth_gt)
        np.testing.assert_array_equal(fa.T_world_cam, fb.T_world_cam)
    assert not np.array_equal(a.frames[0].depth_gt, c.frames[0].depth_gt)


def _rot_deg(P: np.ndarray) -> np.ndarray:
    c = (np.einsum("nji,nji->n", P[:-1, :3, :3], P[1:, :3, :3]) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@pytest.mark.parametrize("kind", KINDS)
def test_kinds_stay_in_their_documented_ranges(kind: str) -> None:
    w = make_world(kind, 1, frames=8, width=80, height=60)
    assert len(w.frames) == 8 and w.kind == kind
    f = w.frames[0]
    assert f.depth is None and f.depth_gt is not None and f.depth_gt.dtype == np.float32
    np.testing.assert_array_equal(f.T_world_cam, f.T_world_cam_gt)
    P = w.poses
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    rot = _rot_deg(P)
    D = w.depth_gt
    v = D[D > 0]
    if kind == "closeup":
        assert np.all(steps < 0.035) and np.percentile(v, 5) > 0.08 and np.percentile(v, 95) < 0.8
    elif kind in ("room", "flat"):
        assert np.all((steps > 0.149) & (steps < 0.301)) and np.percentile(v, 95) < 6.5
    elif kind == "rotation":
        assert np.all((steps > 0.0099) & (steps < 0.0401))
        assert np.all((rot > 4.0) & (rot < 18.0))
    else:
        assert np.all((steps > 0.299) & (steps < 1.001)) and np.percentile(v, 95) > 10.0
        assert np.mean(D == 0) < 0.6
    G, fid = w.gt_surface(stride=2)
    assert G.shape[1] == 3 and len(G) == len(fid) and set(np.unique(fid)) <= set(range(8))


def test_texture_strength_spans_rich_to_flat() -> None:
    s = np.array([texture_strength_for(k) for k in range(10)])
    assert s.min() < 0.15 and s.max() > 0.85 and np.all((s >= 0) & (s <= 1))
    flat = make_world("flat", 0, frames=1, width=80, height=60)
    rich = make_world("room", 0, frames=1, width=80, height=60)
    assert flat.texture_strength == rich.texture_strength  # the same sequence in every kind
