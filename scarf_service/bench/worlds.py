"""Held-out procedural worlds with their own ray caster (issue 12), independent of ``datasets.synthetic``.

Scenes are sets of primitives: oriented boxes (seen from outside, or from inside for rooms) and bounded
rectangles (ground planes, table tops). ``render`` casts one ray per pixel centre against every primitive
at once (vectorized numpy, slab test in each primitive's local frame) and returns the exact z-depth; the
colour image is shaded (Lambert + ambient) and slightly blurred (optics), with a
procedural texture (multi-scale value noise, stripes, checkers, blobs) whose contrast is
``texture_strength`` ∈ [0, 1].

World frame: y points down (as the OpenCV camera of an upright camera), floors at y = 0, "up" is -y.
Poses are camera-to-world ``T_world_cam`` (4, 4), metres, OpenCV camera axes.

Scene kinds (``KINDS``), each randomized by seed (layout, sizes, colours, texture, trajectory):
``closeup`` (table-top objects at 0.1–0.6 m, low contrast, 0.5–3 cm steps), ``room`` (3–6 m room with
furniture, walking 0.15–0.3 m per frame while turning), ``rotation`` (indoor, rotating 5–15° per frame on
a 1–4 cm baseline), ``flat`` (a room with nearly flat texture on most surfaces), ``open`` (buildings at
5–40 m on a ground plane, forward motion 0.3–1 m per frame). ``texture_strength`` follows a golden-ratio
sequence over seeds, so every kind spans rich to nearly flat texture across any 10 consecutive seeds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

from scarf_service.datasets.base import FrameRecord
from scarf_service.eval.recon import VOXEL_INDOOR, VOXEL_OUTDOOR, backproject_frames
from scarf_service.geometry.camera import Camera

KINDS: tuple[str, ...] = ("closeup", "room", "rotation", "flat", "open")
_GOLDEN = 0.6180339887498949
_EPS = 1e-6


# -- primitives --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Prim:
    """A box (``half`` (3,) half-extents, all > 0) or a rectangle (``half[2] == 0``: the plane z = 0 of the
    local frame, bounded by ``half[0]``, ``half[1]``). ``center`` (3,) world metres; ``R`` (3, 3) local axes
    as columns (world_from_local). ``inside``: a box seen from inside (a room). Texture: ``color`` (3,) in
    [0, 1], ``cell`` noise cell size (m), ``pattern`` weights (noise, stripes, checkers, blobs) (4,),
    ``contrast`` multiplier of the scene's texture strength, ``tex_seed`` hash seed."""

    center: np.ndarray
    R: np.ndarray
    half: np.ndarray
    color: np.ndarray
    inside: bool = False
    cell: float = 0.1
    pattern: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    contrast: float = 1.0
    tex_seed: int = 0

    @property
    def is_rect(self) -> bool:
        return bool(self.half[2] == 0)


def rot_y(angle: float) -> np.ndarray:
    """Rotation (3, 3) about the world y axis by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(angle: float) -> np.ndarray:
    """Rotation (3, 3) about the x axis by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def box(center: tuple[float, float, float] | np.ndarray, size: tuple[float, float, float] | np.ndarray,
        yaw: float = 0.0, **kw: object) -> Prim:
    """A box of full ``size`` (3,) m centred at ``center`` (3,), rotated by ``yaw`` about y."""
    return Prim(np.asarray(center, np.float64), rot_y(yaw), 0.5 * np.asarray(size, np.float64),
                color=np.asarray(kw.pop("color", (0.6, 0.6, 0.6)), np.float64), **kw)  # type: ignore[arg-type]


def horizontal_rect(center: tuple[float, float, float] | np.ndarray, size_x: float, size_z: float,
                    **kw: object) -> Prim:
    """A horizontal rectangle (a floor or table top, normal along world y) of ``size_x`` × ``size_z`` m."""
    R = rot_x(np.pi / 2)  # local z -> world -y: the plane's normal is vertical, local x/y span world x/z
    return Prim(np.asarray(center, np.float64), R, np.array([0.5 * size_x, 0.5 * size_z, 0.0]),
                color=np.asarray(kw.pop("color", (0.5, 0.5, 0.5)), np.float64), **kw)  # type: ignore[arg-type]


# -- ray casting ------------------------------------------------------------------------------------------
def _intersect(prim: Prim, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter t (P,) (inf where missed) and hit face axis (P,) int8 of rays ``o + t·d`` (o (3,),
    d (P, 3) world) against ``prim``; t is in units of ``d`` (with d = R·(x, y, 1) it is the z-depth)."""
    ol = prim.R.T @ (o - prim.center)
    dl = d @ prim.R  # (P, 3): R^T d for every ray
    if prim.is_rect:
        dz = dl[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -ol[2] / dz
        q = ol[None, :2] + t[:, None] * dl[:, :2]
        ok = (t > _EPS) & np.all(np.abs(q) <= prim.half[None, :2], axis=1) & np.isfinite(t)
        return np.where(ok, t, np.inf), np.full(len(d), 2, np.int8)
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    inv = 1.0 / dl
    ta = (-prim.half[None] - ol[None]) * inv
    tb = (prim.half[None] - ol[None]) * inv
    tlo, thi = np.minimum(ta, tb), np.maximum(ta, tb)
    if prim.inside:
        t = np.minimum(np.minimum(thi[:, 0], thi[:, 1]), thi[:, 2])
        f = np.where(thi[:, 0] <= thi[:, 1], np.where(thi[:, 0] <= thi[:, 2], 0, 2),
                     np.where(thi[:, 1] <= thi[:, 2], 1, 2))
        return np.where(t > _EPS, t, np.inf), f.astype(np.int8)
    tmin = np.maximum(np.maximum(tlo[:, 0], tlo[:, 1]), tlo[:, 2])
    tmax = np.minimum(np.minimum(thi[:, 0], thi[:, 1]), thi[:, 2])
    ok = (tmax >= tmin) & (tmin > _EPS)
    f = np.where(tlo[:, 0] >= tlo[:, 1], np.where(tlo[:, 0] >= tlo[:, 2], 0, 2), np.where(tlo[:, 1] >= tlo[:, 2], 1, 2))
    return np.where(ok, tmin, np.inf), f.astype(np.int8)


def cast(prims: list[Prim], o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays (o (3,), d (P, 3)) against all ``prims``: t (P,) (inf = sky), primitive index
    (P,) int32 (-1 = sky), face axis (P,) int8."""
    P = len(d)
    best = np.full(P, np.inf)
    pid = np.full(P, -1, np.int32)
    face = np.zeros(P, np.int8)
    d2 = np.einsum("pi,pi->p", d, d)
    for k, pr in enumerate(prims):
        sub = None
        if not pr.inside and not pr.is_rect:  # bounding-sphere cull: only rays passing within its radius
            w = pr.center - o
            r2 = float(pr.half @ pr.half)
            if float(w @ w) > r2:
                proj = d @ w
                sub = np.nonzero((proj > 0) & (float(w @ w) - proj * proj / d2 <= r2))[0]
                if len(sub) == 0:
                    continue
        if sub is None:
            t, f = _intersect(pr, o, d)
            closer = t < best
            best = np.where(closer, t, best)
            pid = np.where(closer, k, pid)
            face = np.where(closer, f, face)
        else:
            t, f = _intersect(pr, o, d[sub])
            closer = t < best[sub]
            idx = sub[closer]
            best[idx], pid[idx], face[idx] = t[closer], k, f[closer]
    return best, pid, face


# -- texture ----------------------------------------------------------------------------------------------
def _hash(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Pseudo-random values in [0, 1) of integer lattice points (vectorized integer hash)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (seed.astype(np.int64) * 83492791)
    h = h & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = (h >> 16) ^ h
    return (h & 0xFFFFFF).astype(np.float64) / float(0x1000000)


def value_noise(u: np.ndarray, v: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1] at lattice coordinates (u, v) (P,), one lattice per ``seed`` (P,)."""
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    a, b = _hash(iu, iv, seed), _hash(iu + 1, iv, seed)
    c, e = _hash(iu, iv + 1, seed), _hash(iu + 1, iv + 1, seed)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + e * fu) * fv


def texture(uv: np.ndarray, seed: np.ndarray, cell: float, pattern: np.ndarray) -> np.ndarray:
    """Texture signal in [-1, 1] at surface coordinates ``uv`` (P, 2) metres: a mix (weights ``pattern``
    (4,)) of 4-octave value noise with cell ``cell`` m (octave gain 0.75: fine grain keeps its energy),
    stripes, checkers and blobs, plus a fine speckle (cell / 6); ``seed`` (P,) selects the lattice (one per
    face). The mix is amplified (×1.8) and clipped, so that strong texture has hard, corner-rich edges."""
    u, v = uv[:, 0] / cell, uv[:, 1] / cell
    fbm = np.zeros(len(u))
    for o in range(4):
        f = 2.0 ** o
        fbm += (value_noise(u * f + 17.3 * o, v * f - 5.1 * o, seed + 101 * o) - 0.5) * 0.75 ** o
    fbm *= 2.0 / 2.73
    ang = _hash(seed, seed + 7, seed + 3) * np.pi
    stripes = np.tanh(3.0 * np.sin(2 * np.pi * (np.cos(ang) * u + np.sin(ang) * v) / 1.7))
    checks = np.sign(np.sin(np.pi * u / 1.3) * np.sin(np.pi * v / 1.3))
    blobs = np.tanh(12.0 * (value_noise(u * 0.45 + 3.7, v * 0.45 + 1.9, seed + 977) - 0.6))
    sig = np.stack([fbm, stripes, checks, blobs], 1)
    speckle = value_noise(u * 6.0 + 0.37, v * 6.0 + 0.71, seed + 4243) - 0.5
    mix = sig @ pattern / max(float(pattern.sum()), 1e-9) + 0.8 * speckle
    return np.clip(1.8 * mix, -1.0, 1.0)


# -- rendering --------------------------------------------------------------------------------------------
@dataclass
class Scene:
    """Primitives, the scene's ``texture_strength`` ∈ [0, 1], light direction (3,) and sky colour (3,)."""

    prims: list[Prim]
    texture_strength: float
    light: np.ndarray = field(default_factory=lambda: np.array([0.3, -1.0, 0.45]) / np.linalg.norm([0.3, -1.0, 0.45]))
    sky: np.ndarray | None = None
    max_range: float = 80.0


def _rays(K: np.ndarray, width: int, height: int, R: np.ndarray) -> np.ndarray:
    """World directions (H·W, 3) of the pixel-centre rays, scaled to unit camera z (so t = z-depth)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    return dc @ R.T


def _shade(scene: Scene, o: np.ndarray, d: np.ndarray, t: np.ndarray, pid: np.ndarray,
           face: np.ndarray) -> np.ndarray:
    """RGB (P, 3) float in [0, 1] of cast rays."""
    P = len(d)
    rgb = np.empty((P, 3))
    if scene.sky is not None:
        up = -d[:, 1] / np.linalg.norm(d, axis=1)
        rgb[:] = scene.sky[None] * (0.85 + 0.15 * up[:, None])
    else:
        rgb[:] = 0.0
    for k, pr in enumerate(scene.prims):
        idx = np.nonzero(pid == k)[0]
        if len(idx) == 0:
            continue
        fk = face[idx].astype(np.int64)
        dk = d[idx]
        q = (o[None] + t[idx, None] * dk - pr.center[None]) @ pr.R  # local coordinates (n, 3)
        other = np.array([[1, 2], [0, 2], [0, 1]])[fk]
        uv = np.take_along_axis(q, other, axis=1)
        n = pr.R.T[fk]  # the face's axis in world (n, 3)
        n = np.where((np.sum(n * dk, 1) > 0)[:, None], -n, n)
        side = np.take_along_axis(q, fk[:, None], 1)[:, 0] > 0
        seeds = pr.tex_seed * 7 + fk * 2 + side
        sig = texture(uv, seeds, pr.cell, pr.pattern)
        tint = 0.92 + 0.16 * _hash(seeds, seeds + 11, seeds + 5)  # per-face brightness variation
        lam = 0.55 + 0.45 * np.clip(-(n @ scene.light), 0.0, 1.0)
        shade = tint * (1.0 + 0.8 * pr.contrast * scene.texture_strength * sig) * lam
        rgb[idx] = pr.color[None] * shade[:, None]
    return rgb


def render(scene: Scene, camera: Camera, T_world_cam: np.ndarray, *, blur: float = 0.5,
           rng: np.random.Generator | None = None, image_noise: float = 1.2) -> tuple[np.ndarray, np.ndarray]:
    """Render one view: (image (H, W, 3) uint8 RGB, z-depth (H, W) float32 metres, 0 = sky / beyond
    ``scene.max_range``). One ray per pixel centre; the colour is blurred (Gaussian, ``blur`` px) and gets
    Gaussian sensor noise of ``image_noise`` grey levels (drawn from ``rng``; none without one)."""
    K, W, H = camera.K, camera.width, camera.height
    R, o = np.asarray(T_world_cam[:3, :3], np.float64), np.asarray(T_world_cam[:3, 3], np.float64)
    d = _rays(K, W, H, R)
    t, pid, face = cast(scene.prims, o, d)
    depth = np.where(np.isfinite(t) & (t <= scene.max_range), t, 0.0).reshape(H, W).astype(np.float32)
    img: np.ndarray = _shade(scene, o, d, t, pid, face).reshape(H, W, 3).astype(np.float32) * 255.0
    if blur > 0:  # optics: a slight blur against the aliasing of fine texture
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur), np.float32)
    if rng is not None and image_noise > 0:
        img = np.asarray(img + rng.normal(0.0, image_noise, img.shape), np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), depth


# -- trajectories -----------------------------------------------------------------------------------------
def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose (4, 4): camera at ``position`` (3,) looking at ``target`` (3,), upright
    (world y down), rolled by ``roll`` radians about its optical axis."""
    z = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = position
    return T


def _direction(yaw: float, pitch: float) -> np.ndarray:
    """Unit view direction with heading ``yaw`` (about world y, 0 = +z) and ``pitch`` (> 0 looks down)."""
    return np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])


def _random_color(rng: np.random.Generator, sat: float = 0.5) -> np.ndarray:
    base = rng.uniform(0.35, 0.85)
    return np.clip(base * (1.0 + sat * rng.uniform(-0.5, 0.5, 3)), 0.08, 0.95)


def _pattern(rng: np.random.Generator) -> np.ndarray:
    w = rng.dirichlet([1.0, 0.5, 0.4, 0.6])
    w[0] += 0.3  # every surface has some noise
    return w


def texture_strength_for(seed: int) -> float:
    """Texture strength of seed ``seed``: a golden-ratio sequence over [0.03, 1] (10 consecutive seeds
    cover rich to nearly flat)."""
    return float(0.03 + 0.97 * ((seed * _GOLDEN + 0.5) % 1.0))


# -- scene builders -----------------------------------------------------------------------------------------
def _room(rng: np.random.Generator, *, flat: bool) -> tuple[Scene, np.ndarray, tuple[float, float]]:
    """A box room (3–6 m) with 4–8 furniture boxes along the walls. Returns (scene without strength set,
    free rectangle (xmin, xmax, zmin, zmax) for the camera, (width, depth))."""
    Wr, Dr, Hr = rng.uniform(3.0, 6.0), rng.uniform(3.0, 6.0), rng.uniform(2.4, 3.0)
    flat_c = 0.12 if flat else 1.0
    prims = [Prim(np.array([0.0, -Hr / 2, 0.0]), np.eye(3), np.array([Wr / 2, Hr / 2, Dr / 2]),
                  color=_random_color(rng, 0.3), inside=True, cell=rng.uniform(0.15, 0.6),
                  pattern=_pattern(rng), contrast=flat_c, tex_seed=int(rng.integers(1 << 20)))]
    band = 0.85
    n_f = int(rng.integers(4, 9))
    rich_left = int(rng.integers(1, 3)) if flat else n_f
    for k in range(n_f):
        wall = int(rng.integers(4))
        sx, sz = rng.uniform(0.3, 0.8), rng.uniform(0.25, 0.7)
        sy = rng.uniform(0.3, 1.9)
        along = rng.uniform(-0.5, 0.5)
        if wall < 2:  # walls at x = ±Wr/2
            cx = (1 if wall == 0 else -1) * (Wr / 2 - band / 2 - 0.05)
            cz = along * (Dr - 1.0)
        else:
            cz = (1 if wall == 2 else -1) * (Dr / 2 - band / 2 - 0.05)
            cx = along * (Wr - 1.0)
        prims.append(box((cx, -sy / 2, cz), (sx, sy, sz), yaw=float(rng.uniform(-0.6, 0.6)),
                         color=_random_color(rng), cell=float(rng.uniform(0.03, 0.15)), pattern=_pattern(rng),
                         contrast=1.0 if k < rich_left else flat_c, tex_seed=int(rng.integers(1 << 20))))
    free = np.array([-Wr / 2 + 1.05, Wr / 2 - 1.05, -Dr / 2 + 1.05, Dr / 2 - 1.05])
    return Scene(prims, 1.0), free, (Wr, Dr)


def _walk(rng: np.random.Generator, n: int, free: np.ndarray) -> np.ndarray:
    """Walking poses (n, 4, 4) inside ``free``: 0.15–0.3 m steps, heading turning 3–12° per frame (and
    back toward the centre at the free region's edge), view direction yawed off the heading by ±25°."""
    pos = np.array([rng.uniform(free[0], free[1]) * 0.5, -rng.uniform(1.2, 1.6), rng.uniform(free[2], free[3]) * 0.5])
    heading = rng.uniform(-np.pi, np.pi)
    turn = rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(3.0, 12.0))
    off_phase, off_amp = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(0.0, 25.0))
    pitch0 = np.radians(rng.uniform(5.0, 18.0))
    poses = []
    for i in range(n):
        yaw = heading + off_amp * np.sin(off_phase + 0.35 * i)
        pitch = pitch0 + np.radians(3.0) * np.sin(0.5 * i + off_phase)
        poses.append(look_at(pos, pos + _direction(yaw, pitch), roll=np.radians(rng.normal(0, 1.5))))
        step = rng.uniform(0.15, 0.3)
        ahead = pos + 2.0 * step * np.array([np.sin(heading), 0.0, np.cos(heading)])
        if not (free[0] <= ahead[0] <= free[1] and free[2] <= ahead[2] <= free[3]):
            to_c = np.arctan2(-pos[0], -pos[2])  # steer toward the room centre, at most 15° per frame
            diff = (to_c - heading + np.pi) % (2 * np.pi) - np.pi
            heading += float(np.clip(diff, -np.radians(15.0), np.radians(15.0)))
        else:
            heading += turn + rng.normal(0.0, np.radians(2.0))
        pos = pos + step * np.array([np.sin(heading), 0.0, np.cos(heading)])
        pos[0] = np.clip(pos[0], free[0] - 0.3, free[1] + 0.3)
        pos[2] = np.clip(pos[2], free[2] - 0.3, free[3] + 0.3)
    return np.stack(poses)


def _rotate_in_place(rng: np.random.Generator, n: int, free: np.ndarray) -> np.ndarray:
    """Hand-held rotation: 1–4 cm baselines, 5–15° rotation per frame (mostly yaw, some pitch)."""
    pos = np.array([rng.uniform(free[0], free[1]) * 0.3, -rng.uniform(1.3, 1.7), rng.uniform(free[2], free[3]) * 0.3])
    yaw, pitch = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(0.0, 15.0))
    sgn = rng.choice([-1.0, 1.0])
    poses = []
    for _ in range(n):
        poses.append(look_at(pos, pos + _direction(yaw, pitch), roll=np.radians(rng.normal(0, 2.0))))
        yaw += sgn * np.radians(rng.uniform(5.0, 15.0))
        pitch = np.clip(pitch + np.radians(rng.normal(0.0, 3.0)), np.radians(-15), np.radians(30))
        step = rng.normal(0.0, 1.0, 3)
        pos = pos + step / np.linalg.norm(step) * rng.uniform(0.01, 0.04)
    return np.stack(poses)


def _closeup(rng: np.random.Generator, n: int) -> tuple[Scene, np.ndarray]:
    """Table top with 4–9 small objects (3–15 cm) and a back panel; a camera 0.25–0.4 m above the table
    looking down 50–70°, moving 0.5–3 cm per frame (like a robot arm). Low contrast (×0.4)."""
    low = 0.4
    prims = [horizontal_rect((0.0, 0.0, 0.0), 3.0, 3.0, color=_random_color(rng, 0.3), cell=rng.uniform(0.02, 0.06),
                             pattern=_pattern(rng), contrast=low, tex_seed=int(rng.integers(1 << 20)))]
    prims.append(box((0.0, -0.4, 0.55 + rng.uniform(0.0, 0.2)), (3.0, 0.8, 0.02), color=_random_color(rng, 0.3),
                     cell=0.05, pattern=_pattern(rng), contrast=low, tex_seed=int(rng.integers(1 << 20))))
    for _ in range(int(rng.integers(4, 10))):
        s = rng.uniform(0.03, 0.15, 3)
        c = (rng.uniform(-0.2, 0.2), -s[1] / 2, rng.uniform(-0.05, 0.35))
        prims.append(box(c, s, yaw=float(rng.uniform(-np.pi, np.pi)), color=_random_color(rng),
                         cell=float(rng.uniform(0.008, 0.03)), pattern=_pattern(rng), contrast=low,
                         tex_seed=int(rng.integers(1 << 20))))
    h = rng.uniform(0.25, 0.4)
    pitch = np.radians(rng.uniform(50.0, 70.0))
    target = np.array([rng.uniform(-0.05, 0.05), 0.0, rng.uniform(0.1, 0.2)])
    back = h / np.tan(pitch)
    start = target + np.array([0.0, -h, -back])
    vel = rng.normal(0.0, 1.0, 3) * np.array([1.0, 0.3, 0.6])
    vel = vel / np.linalg.norm(vel)
    poses = []
    pos = start.copy()
    for i in range(n):
        tgt = target + 0.04 * np.array([np.sin(0.3 * i), 0.0, np.cos(0.25 * i)]) + (pos - start) * 0.5
        poses.append(look_at(pos, tgt, roll=np.radians(rng.normal(0, 1.0))))
        vel = vel + rng.normal(0.0, 0.4, 3) * np.array([1.0, 0.3, 0.6])
        vel = vel / np.linalg.norm(vel)
        nxt = pos + vel * rng.uniform(0.005, 0.03)
        nxt[1] = np.clip(nxt[1], -h - 0.05, -h + 0.05)
        if np.linalg.norm((nxt - start)[[0, 2]]) > 0.15:  # stay above the table's object area
            vel = -vel
            nxt = pos + vel * rng.uniform(0.005, 0.03)
        pos = nxt
    return Scene(prims, 1.0), np.stack(poses)


def _open(rng: np.random.Generator, n: int) -> tuple[Scene, np.ndarray]:
    """A street: ground plane, buildings (4–20 m wide, 4–25 m tall) at 5–40 m to both sides and ahead;
    camera 1.4–1.8 m high moving forward 0.3–1 m per frame with gentle turning; sky beyond."""
    steps = rng.uniform(0.3, 1.0, n)
    length = float(steps.sum()) + 60.0
    prims = [horizontal_rect((0.0, 0.0, length / 2 - 20.0), 200.0, length + 80.0, color=_random_color(rng, 0.2),
                             cell=rng.uniform(0.15, 0.5), pattern=_pattern(rng), contrast=1.0,
                             tex_seed=int(rng.integers(1 << 20)))]
    z = -15.0
    while z < length:
        for side in (-1.0, 1.0):
            if rng.uniform() < 0.2:
                continue
            w, d_, hgt = rng.uniform(4.0, 20.0), rng.uniform(4.0, 15.0), rng.uniform(4.0, 25.0)
            lat = side * (rng.uniform(5.0, 20.0) + w / 2)
            prims.append(box((lat, -hgt / 2, z + d_ / 2), (w, hgt, d_), yaw=float(rng.uniform(-0.3, 0.3)),
                             color=_random_color(rng), cell=float(rng.uniform(0.3, 1.5)), pattern=_pattern(rng),
                             contrast=1.0, tex_seed=int(rng.integers(1 << 20))))
        z += rng.uniform(6.0, 16.0)
    for _ in range(int(rng.integers(3, 7))):  # free-standing boxes (kiosks, vans) near the road
        s = rng.uniform(1.0, 3.0, 3)
        prims.append(box((rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 6.0), -s[1] / 2, rng.uniform(5.0, length)), s,
                         yaw=float(rng.uniform(-np.pi, np.pi)), color=_random_color(rng),
                         cell=float(rng.uniform(0.1, 0.4)), pattern=_pattern(rng), contrast=1.0,
                         tex_seed=int(rng.integers(1 << 20))))
    far = float(steps.sum()) + rng.uniform(30.0, 45.0)  # a far facade across the street, 30-45 m past the end
    fh = rng.uniform(8.0, 16.0)
    prims.append(box((0.0, -fh / 2, far), (80.0, fh, 2.0), color=_random_color(rng),
                     cell=2.0, pattern=_pattern(rng), contrast=1.0, tex_seed=int(rng.integers(1 << 20))))
    heading, turn = rng.uniform(-0.1, 0.1), np.radians(rng.uniform(-1.5, 1.5))
    pos = np.array([rng.uniform(-1.0, 1.0), -rng.uniform(1.4, 1.8), 0.0])
    pitch = np.radians(rng.uniform(0.0, 6.0))
    poses = []
    for i in range(n):
        poses.append(look_at(pos, pos + _direction(heading, pitch), roll=np.radians(rng.normal(0, 0.7))))
        heading = np.clip(heading + turn + rng.normal(0, np.radians(0.8)), -0.25, 0.25)
        pos = pos + steps[i] * np.array([np.sin(heading), 0.0, np.cos(heading)])
        pos[0] = np.clip(pos[0], -2.0, 2.0)
    sky = np.array([0.55, 0.7, 0.92]) * rng.uniform(0.85, 1.05)
    return Scene(prims, 1.0, sky=sky, max_range=80.0), np.stack(poses)


# -- sequences --------------------------------------------------------------------------------------------
@dataclass
class WorldSequence:
    """A rendered held-out sequence: ``frames`` (FrameRecord, depth None, depth_gt exact), the scene,
    its ``kind``, ``seed``, ``texture_strength``, evaluation ``voxel`` (m)."""

    kind: str
    seed: int
    frames: list[FrameRecord]
    scene: Scene
    texture_strength: float
    voxel: float

    @property
    def depth_gt(self) -> np.ndarray:
        """(N, H, W) float32 exact z-depth (0 = sky)."""
        return np.stack([f.depth_gt for f in self.frames])  # type: ignore[misc]

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) true camera-to-world poses."""
        return np.stack([f.T_world_cam_gt for f in self.frames])  # type: ignore[misc]

    def gt_surface(self, stride: int = 2, max_depth: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """GT surface samples: the exact depth of every frame back-projected with the true poses, every
        ``stride``-th pixel: (points (M, 3) float64 world, frame index (M,) int64)."""
        K = self.frames[0].camera.K
        return backproject_frames(self.depth_gt, K, self.poses, stride=stride, max_depth=max_depth)


def default_camera(width: int = 320, height: int = 240) -> Camera:
    """Pinhole camera with a 62° horizontal field of view, principal point at the image centre."""
    f = 0.5 * width / np.tan(np.radians(31.0))
    return Camera("pinhole", width, height, f, f, (width - 1) / 2, (height - 1) / 2)


def make_world(kind: str, seed: int, frames: int = 21, width: int = 320, height: int = 240) -> WorldSequence:
    """Build and render scene ``kind`` (``KINDS``) with ``seed``: ``frames`` posed frames at
    ``width`` × ``height``. Deterministic per (kind, seed, frames, size)."""
    if kind not in KINDS:
        raise ValueError(f"unknown world kind {kind!r}; expected one of {list(KINDS)}")
    rng = np.random.default_rng([seed, KINDS.index(kind), 12])
    if kind == "closeup":
        scene, poses = _closeup(rng, frames)
    elif kind == "open":
        scene, poses = _open(rng, frames)
    else:
        scene, free, _ = _room(rng, flat=(kind == "flat"))
        poses = _rotate_in_place(rng, frames, free) if kind == "rotation" else _walk(rng, frames, free)
    strength = texture_strength_for(seed)
    scene = dataclasses.replace(scene, texture_strength=strength)
    cam = default_camera(width, height)
    noise_rng = np.random.default_rng([seed, KINDS.index(kind), 99])
    recs = []
    for i, T in enumerate(poses):
        img, depth = render(scene, cam, T, rng=noise_rng)
        recs.append(FrameRecord(keyframe_id=f"{kind}{seed:03d}-{i:04d}", timestamp=0.5 * i, camera=cam,
                                T_world_cam=T.copy(), image=img, depth=None, T_world_cam_gt=T.copy(),
                                depth_gt=depth, index=i))
    return WorldSequence(kind, seed, recs, scene, strength, VOXEL_OUTDOOR if kind == "open" else VOXEL_INDOOR)
