"""Synthetic worlds rendered with Open3D ray casting: exact depth, poses and surface samples.

Three layouts (all seeded, OpenCV-style world with y pointing down, metres):

- ``room``: the analytic 6 x 5 x 3 m room (``datasets.analytic.default_room``) plus seeded clutter
  boxes; the camera circles an ellipse once (≈ 9 m) looking across the room, 15° down.
- ``corridor``: a 32 m long, 3 m wide, 3 m high corridor with seeded cabinets along the walls; the
  camera walks 27 m down one side, turns, and walks back (≈ 58 m loop).
- ``open``: a 300 m ground plane with tall buildings 30–90 m away and one block of houses close to
  the path; the camera walks a 40 m x 16 m stadium loop, 1.5 m above ground, 5° up. Looking down the
  straights the median depth exceeds 20 m; near the houses it is a few metres. Rays that miss
  (sky) have depth 0 and a sky colour.

Colour is a procedural function of the 3-D hit point (``AnalyticScene.texture``, cell sizes scaled
to the layout) times a mild Lambertian shade, so feature detectors find stable corners. Every path is
a closed loop (the last frame is one step before the first), sampled at ``rate`` Hz (default 10).
``t_hit`` of pinhole rays with z = 1 is z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from scarf_service.datasets.analytic import AnalyticScene, Box, default_room
from scarf_service.datasets.base import FrameRecord, SequenceDataset
from scarf_service.errors import BackendUnavailableError, InvalidInputError
from scarf_service.geometry.camera import Camera
from scarf_service.geometry.projection import pixel_grid

LAYOUTS: tuple[str, ...] = ("room", "corridor", "open")
DEPTH_MODES: tuple[str, ...] = ("gt", "gfm", "none")
SKY_RGB = np.array([150, 190, 230], np.uint8)
LIGHT_DIR = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
#: Kinect-like focal length per pixel of width (525 px at 640 px).
FOCAL_PER_WIDTH = 525.0 / 640.0


def _o3d() -> ModuleType:
    """The open3d module (BackendUnavailableError without it)."""
    try:
        import open3d as o3d
    except ImportError as e:  # pragma: no cover - open3d is a declared dependency
        raise BackendUnavailableError(f"synthetic worlds need open3d ({e})") from None
    return o3d


def box_triangles(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box -> (vertices (8, 3) float32, triangles (12, 3) int32)."""
    lo, hi = np.asarray(box.lo, np.float32), np.asarray(box.hi, np.float32)
    c = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float32)
    v = lo + c * (hi - lo)
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]], np.int32)
    return v, f


def quad_triangles(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Four corners (4, 3) in order -> (vertices (4, 3) float32, triangles (2, 3) int32)."""
    return np.asarray(corners, np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def pinhole_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame rays (H*W, 3) with z = 1 through every pixel centre of a pinhole camera K (3, 3)."""
    u, v = pixel_grid(height, width, np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return rays.reshape(-1, 3)


class SyntheticWorld:
    """A triangle-mesh world with a procedural texture, ray-cast with Open3D.

    ``meshes``: list of (vertices (V, 3), triangles (F, 3)) in world metres. ``texture_scales``: cell
    sizes (m) of the colour noise layers.
    """

    def __init__(self, meshes: list[tuple[np.ndarray, np.ndarray]], seed: int = 0,
                 texture_scales: tuple[float, ...] = (0.32, 0.08, 0.02)) -> None:
        o3d = _o3d()
        if not meshes:
            raise InvalidInputError("a synthetic world needs at least one mesh")
        vs, fs, off = [], [], 0
        for v, f in meshes:
            vs.append(np.asarray(v, np.float32))
            fs.append(np.asarray(f, np.int64) + off)
            off += len(v)
        self.vertices = np.concatenate(vs)
        self.triangles = np.concatenate(fs).astype(np.uint32)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))
        self._texture = AnalyticScene(boxes=[], seed=seed, texture_scales=texture_scales)
        self.seed = seed

    def raycast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays (N, 3) origins / directions (world) -> (t along ``dirs`` in units of |dir| (N,) float64,
        inf on miss; unit normals (N, 3))."""
        o3d = _o3d()
        rays = np.concatenate([np.broadcast_to(origins, np.shape(dirs)), dirs], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        return t, n

    def render(self, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole rendering -> (image (H, W, 3) uint8 RGB, z-depth (H, W) float32 metres, 0 on miss)."""
        rays_c = pinhole_rays(K, width, height)
        T = np.asarray(T_world_cam, np.float64)
        d_world = rays_c @ T[:3, :3].T
        t, nrm = self.raycast(T[:3, 3][None], d_world)
        ok = np.isfinite(t)
        pts = T[:3, 3] + d_world * np.where(ok, t, 0.0)[:, None]
        shade = 0.65 + 0.35 * np.abs(nrm @ LIGHT_DIR)
        albedo = self._texture.texture(pts).astype(np.float32)
        img = np.clip(albedo * shade[:, None].astype(np.float32), 0, 255)
        img = img.astype(np.uint8)
        img[~ok] = SKY_RGB
        depth = np.where(ok, t, 0.0).astype(np.float32)  # rays have z = 1: t_hit is z-depth
        return img.reshape(height, width, 3), depth.reshape(height, width)

    def render_depth(self, K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray) -> np.ndarray:
        """z-depth only (H, W) float32 (no texture): cheaper for GT surface sampling."""
        rays_c = pinhole_rays(K, width, height)
        T = np.asarray(T_world_cam, np.float64)
        t, _ = self.raycast(T[:3, 3][None], rays_c @ T[:3, :3].T)
        return np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(height, width)

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) float64 from world points (N, 3) to the nearest triangle (metres)."""
        o3d = _o3d()
        q = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        return self._scene.compute_distance(q).numpy().astype(np.float64)

    def sample_surface(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` points (n, 3) float32 sampled uniformly by area over every triangle of the world."""
        tri = self.vertices[self.triangles.astype(np.int64)].astype(np.float64)  # (F, 3, 3)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        rng = np.random.default_rng(seed)
        k = rng.choice(len(tri), size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        flip = r1 + r2 > 1
        r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
        t = tri[k]
        p = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
        return p.astype(np.float32)


# ------------------------------------------------------------------------------------------ layouts
def _room_boxes(seed: int) -> list[Box]:
    boxes = list(default_room(seed).boxes)
    rng = np.random.default_rng(seed + 101)
    # clutter on the floor near the walls: small crates (kept out of the camera's ellipse)
    for x, z in ((2.3, 1.6), (-2.4, -1.9), (0.4, -2.2), (-1.0, 2.1)):
        sx, sz, h = rng.uniform(0.25, 0.5), rng.uniform(0.25, 0.5), rng.uniform(0.3, 0.9)
        boxes.append(Box((x - sx, 1.5 - h, z - sz), (x + sx, 1.5, z + sz)))
    return boxes


def _corridor_boxes(seed: int, length: float = 30.0) -> list[Box]:
    rng = np.random.default_rng(seed + 202)
    boxes = [Box((-1.0, -1.5, -1.5), (length + 1.0, 1.5, 1.5), inside=True)]
    x = 1.0
    while x < length - 1.0:
        side = 1 if rng.random() < 0.5 else -1
        w = rng.uniform(0.5, 1.4)
        dz = rng.uniform(0.25, 0.45)
        h = rng.uniform(0.8, 2.6)
        z0, z1 = (1.5 - dz, 1.5) if side > 0 else (-1.5, -1.5 + dz)
        boxes.append(Box((x, 1.5 - h, z0), (x + w, 1.5, z1)))
        x += w + rng.uniform(0.8, 2.5)
    return boxes


def _open_meshes(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed + 303)
    g = 150.0
    meshes = [quad_triangles(np.array([[-g, 1.5, -g], [g, 1.5, -g], [g, 1.5, g], [-g, 1.5, g]]))]
    # far ring of tall buildings
    for a in np.linspace(0, 2 * np.pi, 18, endpoint=False) + rng.uniform(0, 0.2):
        r = rng.uniform(35.0, 80.0)
        cx, cz = 20.0 + r * np.cos(a) * 1.3, r * np.sin(a)
        hw, hd, h = rng.uniform(5, 12), rng.uniform(5, 12), rng.uniform(15, 45)
        meshes.append(box_triangles(Box((cx - hw, 1.5 - h, cz - hd), (cx + hw, 1.5, cz + hd))))
    # a block of houses close to the west turn of the loop (x < 0)
    for k in range(4):
        z = -10.0 + 5.5 * k
        h = rng.uniform(4, 8)
        meshes.append(box_triangles(Box((-17.0, 1.5 - h, z), (-12.0, 1.5, z + 4.0))))
    return meshes


def build_world(layout: str, seed: int = 0) -> SyntheticWorld:
    """The seeded world of ``layout`` (one of ``LAYOUTS``)."""
    if layout == "room":
        return SyntheticWorld([box_triangles(b) for b in _room_boxes(seed)], seed=seed)
    if layout == "corridor":
        return SyntheticWorld([box_triangles(b) for b in _corridor_boxes(seed)], seed=seed,
                              texture_scales=(0.4, 0.1, 0.025))
    if layout == "open":
        return SyntheticWorld(_open_meshes(seed), seed=seed, texture_scales=(2.56, 0.64, 0.16))
    raise InvalidInputError(f"unknown synthetic layout {layout!r}; expected one of {list(LAYOUTS)}")


# ------------------------------------------------------------------------------------- trajectories
def poses_from_heading(pos: np.ndarray, fwd: np.ndarray, pitch_down: np.ndarray | float) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) at positions (N, 3) with horizontal forward vectors (N, 3)
    (y = 0) tilted ``pitch_down`` radians toward +y (down). OpenCV axes, image y toward world +y."""
    f = np.asarray(fwd, np.float64)
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    p = np.broadcast_to(np.asarray(pitch_down, np.float64), (len(f),))
    z = f * np.cos(p)[:, None] + np.array([0.0, 1.0, 0.0]) * np.sin(p)[:, None]
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    T = np.tile(np.eye(4), (len(f), 1, 1))
    T[:, :3, :3] = np.stack([x, y, z], axis=2)
    T[:, :3, 3] = pos
    return T


def stadium_path(s: np.ndarray, length: float, radius: float, x0: float, z0: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Closed stadium loop: a straight of ``length`` along +x at z = z0 - radius, a half circle, the way
    back at z0 + radius, a half circle. ``s`` (N,) arc length -> (xz positions (N, 2), unit tangents
    (N, 2))."""
    per = 2 * length + 2 * np.pi * radius
    s = np.mod(s, per)
    a1, a2, a3 = length, length + np.pi * radius, 2 * length + np.pi * radius
    pos = np.zeros((len(s), 2))
    tan = np.zeros((len(s), 2))
    m = s < a1
    pos[m] = np.stack([x0 + s[m], np.full(m.sum(), z0 - radius)], 1)
    tan[m] = [1.0, 0.0]
    m = (s >= a1) & (s < a2)
    th = (s[m] - a1) / radius - np.pi / 2
    pos[m] = np.stack([x0 + length + radius * np.cos(th), z0 + radius * np.sin(th)], 1)
    tan[m] = np.stack([-np.sin(th), np.cos(th)], 1)
    m = (s >= a2) & (s < a3)
    pos[m] = np.stack([x0 + length - (s[m] - a2), np.full(m.sum(), z0 + radius)], 1)
    tan[m] = [-1.0, 0.0]
    m = s >= a3
    th = (s[m] - a3) / radius + np.pi / 2
    pos[m] = np.stack([x0 + radius * np.cos(th), z0 + radius * np.sin(th)], 1)
    tan[m] = np.stack([-np.sin(th), np.cos(th)], 1)
    return pos, tan


@dataclass(frozen=True)
class LayoutPath:
    """Loop length (m) and default speed (m/s) of a layout's camera path."""

    length: float
    speed: float


def layout_path(layout: str) -> LayoutPath:
    if layout == "room":
        a, b = 1.7, 1.1  # ellipse perimeter (Ramanujan)
        h = ((a - b) / (a + b)) ** 2
        per = np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
        return LayoutPath(float(per), 0.5)
    if layout == "corridor":
        return LayoutPath(2 * 27.0 + 2 * np.pi * 0.7, 1.0)
    if layout == "open":
        return LayoutPath(2 * 40.0 + 2 * np.pi * 8.0, 1.5)
    raise InvalidInputError(f"unknown synthetic layout {layout!r}; expected one of {list(LAYOUTS)}")


def layout_trajectory(layout: str, n: int) -> np.ndarray:
    """``n`` camera-to-world poses (n, 4, 4) evenly spaced (by arc length) around ``layout``'s loop;
    frame n would coincide with frame 0."""
    if n < 2:
        raise InvalidInputError(f"a synthetic trajectory needs at least 2 frames, got {n}")
    u = np.arange(n) / n
    if layout == "room":
        th = 2 * np.pi * u - np.pi / 2  # uniform in angle (close to uniform in arc length)
        pos = np.stack([1.7 * np.cos(th), -0.2 + 0.1 * np.sin(2 * th), -0.2 + 1.1 * np.sin(th)], 1)
        tan = np.stack([-1.7 * np.sin(th), np.zeros(n), 1.1 * np.cos(th)], 1)
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        inward = np.stack([tan[:, 2], np.zeros(n), -tan[:, 0]], 1)  # tangent turned 90° toward the centre
        fwd = tan * np.cos(np.deg2rad(50)) + inward * np.sin(np.deg2rad(50))
        return poses_from_heading(pos, fwd, np.deg2rad(15.0))
    if layout == "corridor":
        L, r = 27.0, 0.7
        xz, tan = stadium_path(u * layout_path(layout).length, L, r, 1.5, 0.0)
        pos = np.stack([xz[:, 0], np.full(n, -0.1), xz[:, 1]], 1)
        fwd = np.stack([tan[:, 0], np.zeros(n), tan[:, 1]], 1)
        return poses_from_heading(pos, fwd, np.deg2rad(5.0))
    if layout == "open":
        L, r = 40.0, 8.0
        xz, tan = stadium_path(u * layout_path(layout).length, L, r, 0.0, 0.0)
        pos = np.stack([xz[:, 0], np.zeros(n), xz[:, 1]], 1)
        fwd = np.stack([tan[:, 0], np.zeros(n), tan[:, 1]], 1)
        return poses_from_heading(pos, fwd, np.deg2rad(-5.0))
    raise InvalidInputError(f"unknown synthetic layout {layout!r}; expected one of {list(LAYOUTS)}")


def default_camera(width: int = 320, height: int = 240) -> Camera:
    """Kinect-like pinhole camera scaled to ``width`` (fx = fy = 525 * width / 640), centred."""
    f = FOCAL_PER_WIDTH * width
    return Camera("pinhole", int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def voxel_select(points: np.ndarray, voxel: float) -> np.ndarray:
    """One original point (the first) per occupied voxel of size ``voxel`` m: (N, 3) -> (M, 3). Unlike a
    voxel mean, every kept point lies exactly where it was (on the surface)."""
    p = np.asarray(points)
    keys = np.floor(p / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    lin = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(lin, return_index=True)
    return p[np.sort(first)]


# ------------------------------------------------------------------------------------------ dataset
class SyntheticDataset(SequenceDataset):
    """A rendered synthetic sequence. Frames are rendered on demand (≈ 0.02 s at 320 x 240).

    ``frames``: number of frames around the loop (default: loop length / (speed / rate), i.e. the
    layout's walking speed at ``rate`` Hz). ``depth``: "gt" (exact), "gfm" (``sim.gfm`` errors with
    confidence, seeded per frame, error levels of a GFM run on batches of ``batch_size``), or "none".
    ``drift`` (m per metre travelled) > 0 drifts the mapper's poses (``sim.drift``), GT in ``T_world_cam_gt``.
    """

    poses_gt: np.ndarray  # always known here (the base allows None)

    def __init__(self, layout: str = "room", *, frames: int | None = None, seed: int = 0, width: int = 320,
                 height: int = 240, depth: str = "gt", rate: float = 10.0, drift: float = 0.0,
                 batch_size: int = 6, session: str = "default", **gfm_levels: float) -> None:
        if layout not in LAYOUTS:
            raise InvalidInputError(f"unknown synthetic layout {layout!r}; expected one of {list(LAYOUTS)}")
        if depth not in DEPTH_MODES:
            raise InvalidInputError(f"synthetic depth must be one of {list(DEPTH_MODES)}, got {depth!r}")
        if width < 8 or height < 8 or rate <= 0:
            raise InvalidInputError(f"bad synthetic size/rate: {width}x{height} at {rate} Hz")
        from scarf_service.sim.gfm import GFM_LEVELS

        unknown = sorted(set(gfm_levels) - set(GFM_LEVELS))
        if unknown:
            raise InvalidInputError(
                f"unknown synthetic option(s) {unknown}; GFM levels are {list(GFM_LEVELS)}")
        path = layout_path(layout)
        if frames is None:
            frames = int(np.ceil(path.length / (path.speed / rate)))
        if frames < 2:
            raise InvalidInputError(f"synthetic frames must be >= 2, got {frames}")
        self.layout = layout
        self.name = f"synthetic:{layout}"
        self.seed = int(seed)
        self.session = session
        self.depth_mode = depth
        self.batch_size = int(batch_size)
        self.gfm_levels = dict(gfm_levels)
        self.world = build_world(layout, self.seed)
        self.camera = default_camera(width, height)
        self.timestamps = np.arange(frames) / float(rate)
        self.poses_gt = layout_trajectory(layout, frames)
        if drift > 0:
            from scarf_service.sim.drift import simulate_drift

            self.poses = simulate_drift(self.poses_gt, seed=self.seed, trans_sigma=drift)
        else:
            self.poses = self.poses_gt.copy()
        self._gt_surface: np.ndarray | None = None

    def _load(self, i: int) -> FrameRecord:
        cam = self.camera
        img, depth_gt = self.world.render(cam.K, cam.width, cam.height, self.poses_gt[i])
        depth: np.ndarray | None = None
        conf: np.ndarray | None = None
        if self.depth_mode == "gt":
            depth = depth_gt
        elif self.depth_mode == "gfm":
            from scarf_service.sim.gfm import simulate_gfm_depth

            d, c = simulate_gfm_depth(depth_gt[None], seed=self.seed * 1_000_003 + i,
                                      batch_size=self.batch_size, **self.gfm_levels)
            depth, conf = d[0], c[0]
        return FrameRecord(keyframe_id=f"{self.layout}-{i:05d}", timestamp=float(self.timestamps[i]),
                           camera=self.camera, T_world_cam=self.poses[i].copy(), image=img, depth=depth,
                           T_world_cam_gt=self.poses_gt[i].copy(), depth_gt=depth_gt, session=self.session,
                           confidence=conf, index=i)

    def gt_surface(self, voxel: float | None = None, max_views: int = 60, subsample: int = 2) -> np.ndarray:
        """Visible true surface (M, 3) float32: exact depth of up to ``max_views`` evenly spread frames
        (every ``subsample``-th pixel row/column) back-projected to the world, voxel-downsampled
        (``voxel`` m; default 0.02 indoors, 0.10 for ``open``). Cached."""
        if self._gt_surface is not None and voxel is None:
            return self._gt_surface
        vox = voxel if voxel is not None else (0.10 if self.layout == "open" else 0.02)
        idx = np.unique(np.linspace(0, len(self) - 1, min(max_views, len(self))).round().astype(int))
        w, h = self.camera.width // subsample, self.camera.height // subsample
        K = self.camera.K.copy()
        K[:2] /= subsample  # rays through a subsampled pixel grid (still exact ray casts)
        K[0, 2] = (self.camera.cx) / subsample
        K[1, 2] = (self.camera.cy) / subsample
        pts = []
        rays_c = pinhole_rays(K, w, h)
        for i in idx:  # one ray cast per view
            T = self.poses_gt[i]
            d_world = rays_c @ T[:3, :3].T
            t, _ = self.world.raycast(T[:3, 3][None], d_world)
            ok = np.isfinite(t)
            pts.append(T[:3, 3] + d_world[ok] * t[ok, None])
        out = voxel_select(np.concatenate(pts), vox).astype(np.float32)
        if voxel is None:
            self._gt_surface = out
        return out

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) from world points (N, 3) to the world's surface (metres)."""
        return self.world.distance_to_surface(points)
