"""An analytic scene: a box room with box furniture and a procedural texture, ray-cast exactly.

Small, dependency-free (numpy only) and exact: the shared ground truth for engine tests. Richer worlds
(corridors, open areas, meshes) live in ``datasets.synthetic``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scarf_service.geometry.projection import pixel_grid


@dataclass(frozen=True)
class Box:
    """Axis-aligned box, ``lo``/``hi`` corners (3,) in metres (world frame). ``inside``: seen from inside."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    inside: bool = False


@dataclass
class AnalyticScene:
    """Boxes plus a texture seed. ``texture_scales`` are the cell sizes (m) of the value-noise layers."""

    boxes: list[Box]
    seed: int = 0
    texture_scales: tuple[float, ...] = (0.32, 0.08, 0.02)
    _palette: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self._palette = rng.integers(20, 236, size=(4096, 3)).astype(np.float32)

    def raycast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays ``(N, 3)`` origins and directions (world) -> (distance along ``dirs`` in units of |dir|
        ``(N,)`` (inf on miss), outward-facing normal ``(N, 3)``)."""
        o = np.asarray(origins, np.float64)
        d = np.asarray(dirs, np.float64)
        n = len(d)
        best = np.full(n, np.inf)
        normal = np.zeros((n, 3))
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
        for box in self.boxes:  # a handful of boxes: the loop is over objects, vectorized over rays
            lo = np.asarray(box.lo)
            hi = np.asarray(box.hi)
            t0 = (lo - o) * inv
            t1 = (hi - o) * inv
            tmin = np.minimum(t0, t1)
            tmax = np.maximum(t0, t1)
            tn = np.nanmax(tmin, axis=1)
            tf = np.nanmin(tmax, axis=1)
            hit = tf >= np.maximum(tn, 0.0)
            if box.inside:
                t = np.where(hit, tf, np.inf)
                axis = np.nanargmin(tmax, axis=1)
            else:
                t = np.where(hit & (tn > 1e-9), tn, np.inf)
                axis = np.nanargmax(tmin, axis=1)
            closer = t < best
            best = np.where(closer, t, best)
            nrm = np.zeros((n, 3))
            nrm[np.arange(n), axis] = -np.sign(d[np.arange(n), axis])
            normal = np.where(closer[:, None], nrm, normal)
        return best, normal

    def texture(self, points: np.ndarray) -> np.ndarray:
        """Procedural colour (N, 3) uint8 at world points (N, 3): blocky value noise at several scales,
        rich in corners for feature detectors."""
        p = np.asarray(points, np.float64)
        acc = np.zeros((len(p), 3), np.float32)
        weights = np.linspace(1.0, 0.6, len(self.texture_scales))
        for k, (s, w) in enumerate(zip(self.texture_scales, weights, strict=True)):
            c = np.floor(p / s + 1e-6).astype(np.int64)
            h = (c[:, 0] * 73856093) ^ (c[:, 1] * 19349663) ^ (c[:, 2] * 83492791) ^ (k * 2654435761)
            acc += w * self._palette[np.abs(h) % len(self._palette)]
        acc /= weights.sum()
        return np.clip(acc, 0, 255).astype(np.uint8)

    def render(self, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole rendering -> (image (H, W, 3) uint8 RGB, z-depth (H, W) float32 metres, 0 on miss)."""
        u, v = pixel_grid(height, width, np.float64)
        rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        return self.render_rays(rays_c, T_world_cam, (height, width))

    def render_rays(self, rays_cam: np.ndarray, T_world_cam: np.ndarray, shape: tuple[int, int]
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Render camera-frame rays (H*W, 3) with z = 1 -> (image, z-depth) reshaped to ``shape``.
        For rays with z != 1, depth is the camera-frame z of the hit point."""
        R = T_world_cam[:3, :3]
        t = T_world_cam[:3, 3]
        d_world = rays_cam @ R.T
        dist, _ = self.raycast(np.broadcast_to(t, d_world.shape), d_world)
        ok = np.isfinite(dist)
        pts = t + d_world * np.where(ok, dist, 0.0)[:, None]
        img = self.texture(pts)
        img[~ok] = 0
        z = np.where(ok, dist * rays_cam[:, 2], 0.0).astype(np.float32)
        return img.reshape(*shape, 3), z.reshape(shape)

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) from world points (N, 3) to the nearest box face (metres)."""
        p = np.asarray(points, np.float64)
        best = np.full(len(p), np.inf)
        for box in self.boxes:
            lo = np.asarray(box.lo)
            hi = np.asarray(box.hi)
            q = np.maximum(lo - p, 0) + np.maximum(p - hi, 0)
            outside = np.linalg.norm(q, axis=1)
            inside_d = np.min(np.minimum(p - lo, hi - p), axis=1)
            is_in = np.all((p >= lo) & (p <= hi), axis=1)
            best = np.minimum(best, np.where(is_in, inside_d, outside))
        return best


def default_room(seed: int = 0) -> AnalyticScene:
    """A 6 x 5 x 3 m room (floor at y = 1.5, OpenCV-style y down) with a table and two cabinets."""
    return AnalyticScene(
        boxes=[
            Box((-3.0, -1.5, -2.5), (3.0, 1.5, 2.5), inside=True),
            Box((-0.6, 0.75, 0.6), (0.6, 1.5, 1.4)),
            Box((-2.9, -0.5, 1.6), (-2.0, 1.5, 2.4)),
            Box((1.8, 0.2, -2.4), (2.9, 1.5, -1.6)),
        ],
        seed=seed,
    )


def look_at(position: np.ndarray, target: np.ndarray, down: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """Camera-to-world pose (4, 4) at ``position`` looking at ``target`` (OpenCV axes, y toward ``down``)."""
    z = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = position
    return T


def orbit_trajectory(n: int, radius: float = 1.2, height: float = 0.0, arc_deg: float = 60.0,
                     target: tuple[float, float, float] = (0.0, 0.5, 1.0), start_deg: float = -90.0) -> np.ndarray:
    """``n`` camera-to-world poses (n, 4, 4) on a horizontal arc around the room centre, looking at ``target``."""
    a = np.deg2rad(start_deg + np.linspace(0.0, arc_deg, n))
    pos = np.stack([radius * np.cos(a), np.full(n, height), radius * np.sin(a)], axis=1)
    return np.stack([look_at(p, np.asarray(target)) for p in pos])
