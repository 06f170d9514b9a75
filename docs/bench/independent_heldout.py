"""An independent black-box accuracy check of scarf: our own scenes, our own depth errors, the HTTP API only.

Written without reading the engine, the project's simulator or its generalization benchmark: the scenes are
rendered here by numpy ray casting (rooms and corridors of planes with boxes, spheres, capped cylinders and
slanted boards; solid procedural textures from rich to nearly flat), the "GFM" depth is corrupted by error
models designed here, and the maps are built by a ``scarf serve`` subprocess (embedded mode) through
``ScarfClient``. Each scene is mapped twice, with the default ("full") config and with "direct aggregation"
(``frame_scale_opt``, ``submap_scale_opt`` and ``point_fusion`` off); both use ``keyframe_selection: all``
because the uploaded frames are keyframes already.

Scene kinds (camera trajectories), ``--frames`` posed frames each (default 36), 256 x 192 pinhole, f = 200 px:

- ``forward``: walking down a corridor, 6-9 cm a frame, a little sway and yaw wobble;
- ``orbit``: orbiting a small object on a pedestal at 0.3-0.8 m from its surface, ~3.5 cm of arc a frame;
- ``rotate``: rotating in place, the camera 5-10 cm in front of the vertical axis (few-cm baselines a batch);
- ``pan``: a slow sideways pan, 2-3 cm a frame, facing a wall 1.5-3 m away with objects in between.

Texture level by seed (``seed % 3``): 0 rich (every surface textured), 1 mixed (walls nearly flat, objects
textured), 2 poor (every surface nearly flat, contrast 2-6 %).

Depth error models (``d`` the true z-depth in metres, ``t`` the frame index):

- ``heavy_scale``: one scale per frame, d' = s_t d, log s_t = mu + x_t, x_t = 0.85 x_{t-1} + 0.03 e_t with
  e_t Student-t (2 degrees of freedom: rare large jumps), mu ~ N(0, 0.08) a common offset, |log s_t| <= 0.5;
  0.5 % smooth multiplicative noise.
- ``affine_warp``: depth-dependent bias and a smooth warp, d' = s_t d (1 + a_t d) W_t(u, v): log s_t AR(1)
  (sigma 0.05, rho 0.7), a_t = a_0 + 0.01 n_t per metre with a_0 ~ U(-0.05, 0.05), and W_t = exp(sum of
  low-order cosines in u and v, amplitude ~2.5 % each), drifting from one random field to another over the run.
- ``disparity``: disparity-like noise, 1 / d' = 1 / (s_t d) + n with n = 0.006 m^-1 (0.6 smooth + 0.4 i.i.d.)
  (relative error grows with depth: 1.8 % at 3 m), s_t ~ logN(0, 0.05) i.i.d.; holes (random ellipses, ~8 % of
  the pixels) and flying pixels (a 2 px band at depth edges takes a random blend of the two sides' depths).
  A confidence map is uploaded: informative on even seeds (0.15 at flying pixels, falling with depth
  elsewhere), uninformative on odd seeds (uniform in [0.5, 1]).

The error draw depends on (model, seed) only: the kinds of one seed share their scale series. Controls, not run
by default (``--models iid_scale,clean``): ``iid_scale`` (log s_t ~ N(0, 0.05) independent per frame, no common
offset, nothing else: the error the engine is built for) and ``clean`` (the true depth: what the metric reaches).

Metrics (our own): the downloaded map (``voxel_size`` 0.01, the server's default confidence percentile) is
voxel-downsampled again at 1 cm; each point's error is its exact distance to the true surface (the minimum of
the primitives' unsigned signed-distance functions); precision@3cm is the fraction within 3 cm, mean / median
error in cm. Recall@3cm: the true surface seen by the uploaded frames (their true depth up to 4 m back-projected,
1 cm voxels) within 3 cm of a map point. The same is computed for every submap's own ``points.ply``.

Usage: ``OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python docs/bench/independent_heldout.py OUT_DIR --seeds 3``
(``--kinds``, ``--models``, ``--frames``, ``--time-budget`` to stop starting new scenes after that many seconds;
``--from-json FILE`` rewrites the JSON and markdown of a finished run).
Writes ``OUT_DIR/independent_heldout.json`` (after every scene) and ``OUT_DIR/independent_heldout.md``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from scipy.ndimage import binary_dilation, gaussian_filter
from scipy.spatial import cKDTree

from scarf_service.bench.server import free_port, start_server, stop_server
from scarf_service.client import ScarfClient

W, H, FOCAL = 256, 192, 200.0
CX, CY = (W - 1) / 2.0, (H - 1) / 2.0
DEPTH_SCALE = 4000.0  # 16-bit PNG units per metre (max 16.4 m)
KINDS = ("forward", "orbit", "rotate", "pan")
MODELS = ("heavy_scale", "affine_warp", "disparity")
CONTROLS = ("iid_scale", "clean")  # not run by default: what the engine is built for, and the true depth
TEXTURES = ("rich", "mixed", "poor")
FULL_CONFIG: dict[str, Any] = {"keyframe_selection": "all"}
DIRECT_CONFIG: dict[str, Any] = {"keyframe_selection": "all", "frame_scale_opt": False,
                                 "submap_scale_opt": False, "point_fusion": False}
Z_UP = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------------- scene model

@dataclass
class Texture:
    """A solid (3-D) procedural texture: ``base`` (3,) RGB in [0, 1], ``contrast``, and K plane waves
    (``dirs`` (K, 3) unit, ``freqs`` (K,) cycles per metre, ``phases`` (K,), ``mix`` (K, 3) colour weights);
    ``sharp`` > 0 turns the sum into sharp-edged patches (tanh), ``checker`` > 0 adds a 3-D checker of that
    cell size (m)."""

    base: np.ndarray
    contrast: float
    dirs: np.ndarray
    freqs: np.ndarray
    phases: np.ndarray
    mix: np.ndarray
    sharp: float
    checker: float

    def color(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) world points (m) -> (N, 3) albedo in [0, 1]."""
        arg = 2.0 * np.pi * (p @ self.dirs.T) * self.freqs + self.phases  # (N, K)
        waves = np.sin(arg)
        v = waves @ self.mix / math.sqrt(len(self.freqs) / 2.0)  # (N, 3), ~unit variance
        if self.sharp > 0:
            v = np.tanh(self.sharp * v)
        if self.checker > 0:
            cells = np.floor(p / self.checker).astype(np.int64).sum(axis=1) % 2
            v = 0.6 * v + 0.8 * (cells[:, None] - 0.5)
        rgb: np.ndarray = np.clip(self.base[None, :] * (1.0 + self.contrast * v), 0.0, 1.0)
        return rgb


def make_texture(rng: np.random.Generator, contrast: float) -> Texture:
    """A random texture of the given contrast (0.02 nearly flat ... 0.5 rich)."""
    k = 14
    dirs = rng.normal(size=(k, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freqs = np.exp(rng.uniform(np.log(2.0), np.log(30.0), size=k))
    mix = rng.normal(size=(k, 3)) * 0.5 + rng.normal(size=(k, 1))  # correlated channels: mostly luminance
    return Texture(base=rng.uniform(0.25, 0.75, size=3), contrast=contrast, dirs=dirs, freqs=freqs,
                   phases=rng.uniform(0, 2 * np.pi, size=k), mix=mix / np.sqrt(2.0),
                   sharp=float(rng.choice([0.0, 2.5, 5.0])),
                   checker=float(rng.choice([0.0, 0.0, rng.uniform(0.05, 0.2)])))


@dataclass
class Primitive:
    """One surface: ``kind`` in room (box seen from inside), box (oriented: ``R`` local-to-world), sphere,
    cylinder (vertical, capped); ``center`` (3,), ``half`` (3,) half sizes (sphere: radius in half[0];
    cylinder: radius half[0], half height half[2]); ``tex`` its texture."""

    kind: str
    center: np.ndarray
    half: np.ndarray
    tex: Texture
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays from ``o`` (3,) along ``d`` (N, 3) unit (world) -> hit distance t (N,) (inf: miss) and
        world normals (N, 3)."""
        n = len(d)
        eps = 1e-6
        if self.kind == "room":
            lo, hi = self.center - self.half, self.center + self.half
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = np.where(d > 0, (hi - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
            ax = np.argmin(tt, axis=1)
            t = tt[np.arange(n), ax]
            nrm = np.zeros((n, 3))
            nrm[np.arange(n), ax] = -np.sign(d[np.arange(n), ax])
            return t, nrm
        if self.kind == "box":
            ol = self.R.T @ (o - self.center)
            dl = d @ self.R  # (R^T d_i) for every row
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (-self.half - ol) / dl
                t2 = (self.half - ol) / dl
            tnear = np.minimum(t1, t2)
            tfar = np.maximum(t1, t2)
            tnear = np.where(np.isnan(tnear), -np.inf, tnear)
            tfar = np.where(np.isnan(tfar), np.inf, tfar)
            t0 = tnear.max(axis=1)
            t_1 = tfar.min(axis=1)
            hit = (t_1 >= t0) & (t0 > eps)
            ax = np.argmax(tnear, axis=1)
            nl = np.zeros((n, 3))
            nl[np.arange(n), ax] = -np.sign(dl[np.arange(n), ax])
            return np.where(hit, t0, np.inf), nl @ self.R.T
        if self.kind == "sphere":
            r = self.half[0]
            oc = o - self.center
            b = d @ oc
            c = oc @ oc - r * r
            disc = b * b - c
            t = -b - np.sqrt(np.maximum(disc, 0.0))
            t = np.where((disc >= 0) & (t > eps), t, np.inf)
            p = o + d * np.where(np.isfinite(t), t, 0.0)[:, None]
            return t, (p - self.center) / r
        # vertical capped cylinder
        r, hh = self.half[0], self.half[2]
        oc = o - self.center
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = d[:, 0] * oc[0] + d[:, 1] * oc[1]
        c = oc[0] ** 2 + oc[1] ** 2 - r * r
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        zs = oc[2] + ts * d[:, 2]
        side_ok = (disc >= 0) & (a > 1e-12) & (ts > eps) & (np.abs(zs) <= hh)
        ts = np.where(side_ok, ts, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = np.where(d[:, 2] < 0, (hh - oc[2]) / d[:, 2], (-hh - oc[2]) / d[:, 2])
        xc = oc[0] + tc * d[:, 0]
        yc = oc[1] + tc * d[:, 1]
        cap_ok = np.isfinite(tc) & (tc > eps) & (xc ** 2 + yc ** 2 <= r * r)
        tc = np.where(cap_ok, tc, np.inf)
        t = np.minimum(ts, tc)
        p = oc + d * np.where(np.isfinite(t), t, 0.0)[:, None]
        nrm = np.zeros((n, 3))
        side = ts <= tc
        nrm[side, 0] = p[side, 0] / r
        nrm[side, 1] = p[side, 1] / r
        nrm[~side, 2] = np.sign(p[~side, 2])
        return t, nrm

    def distance(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) exact unsigned distance to this surface (m)."""
        if self.kind in ("room", "box"):
            q = np.abs((p - self.center) @ self.R) - self.half
            out = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
            dist: np.ndarray = np.abs(out)
            return dist
        if self.kind == "sphere":
            ds: np.ndarray = np.abs(np.linalg.norm(p - self.center, axis=1) - self.half[0])
            return ds
        rel = p - self.center
        dd = np.stack([np.hypot(rel[:, 0], rel[:, 1]) - self.half[0], np.abs(rel[:, 2]) - self.half[2]], axis=1)
        dc: np.ndarray = np.abs(np.minimum(dd.max(axis=1), 0.0) + np.linalg.norm(np.maximum(dd, 0.0), axis=1))
        return dc


@dataclass
class Scene:
    """Primitives, a point light (3,) and camera poses ``poses`` (N, 4, 4) T_world_cam (OpenCV axes)."""

    prims: list[Primitive]
    light: np.ndarray
    poses: np.ndarray
    texture: str

    def distance(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) distance to the nearest true surface (m), in chunks."""
        out = np.empty(len(p))
        for s in range(0, len(p), 200_000):
            chunk = p[s:s + 200_000]
            out[s:s + 200_000] = np.min([pr.distance(chunk) for pr in self.prims], axis=0)
        return out

    def render(self, T: np.ndarray, ss: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """One view: (H, W, 3) uint8 RGB (``ss`` x ``ss`` supersampled, Lambertian + ambient) and (H, W)
        float64 true z-depth (m) at the pixel centres."""
        off = (np.arange(ss) + 0.5) / ss - 0.5
        u = (np.arange(W)[None, :, None, None] + off[None, None, None, :]) * np.ones((H, 1, ss, 1))
        v = (np.arange(H)[:, None, None, None] + off[None, None, :, None]) * np.ones((1, W, 1, ss))
        u, v = u.reshape(-1), v.reshape(-1)
        rgb, _ = self._cast(T, u, v)
        img = rgb.reshape(H, W, ss, ss, 3).mean(axis=(2, 3))
        uc, vc = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        _, z = self._cast(T, uc.reshape(-1), vc.reshape(-1), shade=False)
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8), z.reshape(H, W)

    def _cast(self, T: np.ndarray, u: np.ndarray, v: np.ndarray, shade: bool = True
              ) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (u, v) -> (N, 3) linear RGB (zeros when not ``shade``) and (N,) z-depth."""
        dc = np.stack([(u - CX) / FOCAL, (v - CY) / FOCAL, np.ones_like(u)], axis=1)
        dc_len = np.linalg.norm(dc, axis=1)
        d = (dc / dc_len[:, None]) @ T[:3, :3].T
        o = T[:3, 3]
        best = np.full(len(u), np.inf)
        idx = np.full(len(u), -1)
        normals = np.zeros((len(u), 3))
        for i, pr in enumerate(self.prims):
            t, nrm = pr.intersect(o, d)
            closer = t < best
            best[closer] = t[closer]
            idx[closer] = i
            normals[closer] = nrm[closer]
        z = best / dc_len
        rgb = np.zeros((len(u), 3))
        if shade:
            p = o + d * best[:, None]
            to_l = self.light - p
            dist_l = np.linalg.norm(to_l, axis=1)
            lam = np.abs(np.sum(normals * to_l, axis=1)) / dist_l  # two-sided: thin boards lit on both faces
            light = 0.35 + 0.65 * lam * np.minimum(1.0, 4.0 / dist_l ** 2)
            for i, pr in enumerate(self.prims):
                m = idx == i
                if m.any():
                    rgb[m] = pr.tex.color(p[m]) * light[m, None]
        return rgb, z


def look_at(c: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_cam (4, 4) at ``c`` looking at ``target`` (OpenCV axes: z forward, y down; world z up)."""
    z = target - c
    z = z / np.linalg.norm(z)
    x = np.cross(z, Z_UP)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = c
    return T


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about the world z axis."""
    ca, sa = math.cos(a), math.sin(a)
    return np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about the x axis."""
    ca, sa = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])


def build_scene(kind: str, seed: int, n_frames: int) -> Scene:
    """A random scene of ``kind`` with its trajectory (seeded; texture level from ``seed % 3``)."""
    rng = np.random.default_rng(10_007 * seed + 31 * KINDS.index(kind) + 5)
    texture = TEXTURES[seed % 3]

    def contrast(is_wall: bool) -> float:
        if texture == "rich":
            return float(rng.uniform(0.25, 0.5))
        if texture == "mixed":
            return float(rng.uniform(0.02, 0.05)) if is_wall else float(rng.uniform(0.25, 0.45))
        return float(rng.uniform(0.02, 0.06))

    if kind == "forward":
        size = np.array([9.0, rng.uniform(1.8, 2.6), rng.uniform(2.4, 3.0)])
    else:
        size = np.array([rng.uniform(3.5, 6.0), rng.uniform(3.5, 6.0), rng.uniform(2.4, 3.0)])
    room_c = np.array([size[0] / 2, 0.0, size[2] / 2])
    prims = [Primitive("room", room_c, size / 2, make_texture(rng, contrast(True)))]
    lo, hi = room_c - size / 2, room_c + size / 2

    poses = []
    keep_clear: list[tuple[np.ndarray, float]] = []
    if kind == "forward":
        step = rng.uniform(0.06, 0.09)
        h0 = rng.uniform(1.3, 1.6)
        ph = rng.uniform(0, 2 * np.pi, size=3)
        for i in range(n_frames):
            x = 0.7 + step * i
            c = np.array([x, 0.05 * math.sin(0.35 * i + ph[0]), h0 + 0.02 * math.sin(0.9 * i + ph[1])])
            yaw = math.radians(6.0) * math.sin(0.2 * i + ph[2])
            fwd = rot_z(yaw) @ np.array([1.0, 0.0, -0.12])
            poses.append(look_at(c, c + fwd))
            keep_clear.append((c, 0.45))
    elif kind == "orbit":
        obj_c = np.array([room_c[0] + rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.7, 1.0)])
        r_obj = rng.uniform(0.1, 0.18)
        tex = make_texture(rng, contrast(False))
        shape = rng.choice(["sphere", "box", "cylinder"])
        if shape == "sphere":
            prims.append(Primitive("sphere", obj_c, np.array([r_obj, r_obj, r_obj]), tex))
        elif shape == "box":
            prims.append(Primitive("box", obj_c, np.array([r_obj, r_obj * 0.8, r_obj]), tex,
                                   rot_z(rng.uniform(0, np.pi))))
        else:
            prims.append(Primitive("cylinder", obj_c, np.array([r_obj, r_obj, r_obj * 1.2]), tex))
        ped_h = obj_c[2] - r_obj * 1.2
        prims.append(Primitive("box", np.array([obj_c[0], obj_c[1], ped_h / 2 - 0.001]),
                               np.array([0.06, 0.06, ped_h / 2]), make_texture(rng, contrast(False))))
        radius = r_obj + rng.uniform(0.3, 0.8)
        dang = 0.035 / radius
        a0 = rng.uniform(0, 2 * np.pi)
        dz = rng.uniform(0.1, 0.25)
        for i in range(n_frames):
            a = a0 + dang * i
            c = obj_c + np.array([radius * math.cos(a), radius * math.sin(a), dz])
            poses.append(look_at(c, obj_c))
            keep_clear.append((c, 0.3))
        keep_clear.append((obj_c, radius - 0.05))
    elif kind == "rotate":
        pivot = np.array([room_c[0] + rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(1.3, 1.6)])
        arm = rng.uniform(0.05, 0.10)
        dyaw = math.radians(rng.uniform(2.5, 3.5))
        y0 = rng.uniform(0, 2 * np.pi)
        for i in range(n_frames):
            yaw = y0 + dyaw * i
            fwd = np.array([math.cos(yaw), math.sin(yaw), -0.1])
            c = pivot + arm * np.array([math.cos(yaw), math.sin(yaw), 0.0])
            poses.append(look_at(c, c + fwd))
        keep_clear.append((pivot, 0.8))
    else:  # pan
        wall_dist = rng.uniform(1.5, 3.0)
        step = rng.uniform(0.02, 0.03)
        y_start = -0.5 * step * n_frames
        x_cam = hi[0] - wall_dist
        h0 = rng.uniform(1.2, 1.5)
        for i in range(n_frames):
            c = np.array([x_cam, y_start + step * i, h0])
            tgt = c + np.array([1.0, 0.15 * math.sin(0.1 * i), -0.15])
            poses.append(look_at(c, tgt))
            keep_clear.append((c, 0.45))

    # clutter: boxes, spheres, cylinders and slanted boards away from the cameras
    n_obj = int(rng.integers(5, 9))
    tries = 0
    while n_obj > 0 and tries < 400:
        tries += 1
        shape = rng.choice(["box", "box", "sphere", "cylinder", "board"])
        tex = make_texture(rng, contrast(False))
        xy = rng.uniform(lo[:2] + 0.3, hi[:2] - 0.3)
        if shape == "box":
            half = rng.uniform([0.15, 0.15, 0.15], [0.5, 0.5, 0.6])
            pr = Primitive("box", np.array([xy[0], xy[1], half[2]]), half, tex, rot_z(rng.uniform(0, np.pi)))
        elif shape == "sphere":
            r = rng.uniform(0.12, 0.35)
            pr = Primitive("sphere", np.array([xy[0], xy[1], r + rng.choice([0.0, 0.5])]), np.array([r, r, r]),
                           tex)
        elif shape == "cylinder":
            r, hh = rng.uniform(0.08, 0.3), rng.uniform(0.3, 1.2)
            pr = Primitive("cylinder", np.array([xy[0], xy[1], hh]), np.array([r, r, hh]), tex)
        else:
            half = np.array([rng.uniform(0.3, 0.7), 0.01, rng.uniform(0.4, 0.8)])
            R = rot_z(rng.uniform(0, np.pi)) @ rot_x(math.radians(rng.uniform(20, 60)))
            pr = Primitive("box", np.array([xy[0], xy[1], half[2] * 0.8]), half, tex, R)
        if any(pr.distance(c[None, :])[0] < clear for c, clear in keep_clear):
            continue
        prims.append(pr)
        n_obj -= 1
    light = np.array([room_c[0] + rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), hi[2] - 0.2])
    return Scene(prims, light, np.array(poses), texture)


# --------------------------------------------------------------------------------------------- depth errors

def ar1(rng: np.random.Generator, n: int, rho: float, innov: np.ndarray) -> np.ndarray:
    """(n,) AR(1) series x_t = rho x_{t-1} + innov_t (x_0 = innov_0 / sqrt(1 - rho^2))."""
    x = np.empty(n)
    x[0] = innov[0] / math.sqrt(1 - rho * rho)
    for t in range(1, n):
        x[t] = rho * x[t - 1] + innov[t]
    return x


def smooth_field(rng: np.random.Generator, sigma_px: float) -> np.ndarray:
    """(H, W) Gaussian-filtered white noise of unit standard deviation."""
    f = gaussian_filter(rng.normal(size=(H, W)), sigma_px, mode="reflect")
    out: np.ndarray = f / (f.std() + 1e-12)
    return out


def cosine_field(rng: np.random.Generator, amp: float) -> np.ndarray:
    """(H, W) sum of low-order cosines c_mn cos(pi m u / W) cos(pi n v / H), m, n in 0..2, c ~ N(0, amp)."""
    uu, vv = np.meshgrid(np.arange(W) / W, np.arange(H) / H)
    out = np.zeros((H, W))
    for m in range(3):
        for k in range(3):
            if m == 0 and k == 0:
                continue
            out += rng.normal(0, amp) * np.cos(np.pi * m * uu) * np.cos(np.pi * k * vv)
    return out


@dataclass
class Corrupted:
    """The uploaded depths (N, H, W) float64 m (0 = missing), confidences (N, H, W) or None, and the per-frame
    scale the model applied (N,) (its geometric mean over the frame for affine_warp)."""

    depth: np.ndarray
    confidence: np.ndarray | None
    scales: np.ndarray
    notes: dict[str, Any]


def corrupt(model: str, depths: np.ndarray, seed: int) -> Corrupted:
    """Apply error ``model`` to the true depths (N, H, W) (m)."""
    rng = np.random.default_rng(77 + 1_000 * seed + (MODELS.index(model) if model in MODELS else 9))
    n = len(depths)
    if model == "clean":  # the control: the true depth as it is
        return Corrupted(depths.copy(), None, np.ones(n), {})
    if model == "iid_scale":  # the control: independent per-frame scales, no common offset, nothing else
        s = np.exp(rng.normal(0, 0.05, size=n))
        return Corrupted(depths * s[:, None, None], None, s, {})
    if model == "heavy_scale":
        innov = 0.03 * rng.standard_t(2.0, size=n)
        logs = np.clip(rng.normal(0, 0.08) + ar1(rng, n, 0.85, innov), -0.5, 0.5)
        s = np.exp(logs)
        out = np.stack([s[t] * depths[t] * (1 + 0.005 * smooth_field(rng, 6.0)) for t in range(n)])
        return Corrupted(out, None, s, {})
    if model == "affine_warp":
        logs = ar1(rng, n, 0.7, rng.normal(0, 0.05 * math.sqrt(1 - 0.49), size=n))
        s = np.exp(logs)
        a0 = rng.uniform(-0.05, 0.05)
        a = a0 + 0.01 * rng.normal(size=n)
        fa, fb = cosine_field(rng, 0.025), cosine_field(rng, 0.025)
        out = np.empty_like(depths)
        gm = np.empty(n)
        for t in range(n):
            w = t / max(1, n - 1)
            warp = np.exp((1 - w) * fa + w * fb)
            out[t] = s[t] * depths[t] * np.maximum(0.2, 1 + a[t] * depths[t]) * warp
            gm[t] = float(np.exp(np.mean(np.log(out[t] / depths[t]))))
        return Corrupted(out, None, gm, {"a0_per_m": a0})
    # disparity
    s = np.exp(rng.normal(0, 0.05, size=n))
    informative = seed % 2 == 0
    out = np.empty_like(depths)
    conf = np.empty_like(depths)
    yy, xx = np.mgrid[0:H, 0:W]
    for t in range(n):
        d = depths[t]
        noise = 0.006 * (0.6 * smooth_field(rng, 3.0) + 0.4 * rng.normal(size=(H, W)))
        dn = 1.0 / np.maximum(1.0 / (s[t] * d) + noise, 1e-3)
        # flying pixels: a 2 px band at depth edges takes a blend of the near and far side
        logd = np.log(d)
        edge = np.maximum(np.abs(np.diff(logd, axis=0, append=logd[-1:])),
                          np.abs(np.diff(logd, axis=1, append=logd[:, -1:]))) > 0.08
        band = binary_dilation(edge, iterations=2)
        lo_d = np.minimum.reduce([np.roll(dn, k, axis=ax) for ax in (0, 1) for k in (-3, 3)])
        hi_d = np.maximum.reduce([np.roll(dn, k, axis=ax) for ax in (0, 1) for k in (-3, 3)])
        blend = rng.uniform(0, 1, size=(H, W))
        dn = np.where(band, lo_d + blend * (hi_d - lo_d), dn)
        # holes: random ellipses, ~8 % of the frame
        hole = np.zeros((H, W), bool)
        for _ in range(int(rng.integers(2, 5))):
            cx, cy = rng.uniform(0, W), rng.uniform(0, H)
            ax_, ay = rng.uniform(8, 30), rng.uniform(6, 22)
            hole |= ((xx - cx) / ax_) ** 2 + ((yy - cy) / ay) ** 2 < 1
        dn = np.where(hole, 0.0, dn)
        out[t] = dn
        if informative:
            conf[t] = np.where(band, 0.15, np.clip(1.0 - 0.08 * d, 0.3, 1.0)) * rng.uniform(0.9, 1.0, size=(H, W))
        else:
            conf[t] = rng.uniform(0.5, 1.0, size=(H, W))
    return Corrupted(out, conf.astype(np.float32), s, {"informative_confidence": informative})


# --------------------------------------------------------------------------------------------- upload + eval

def quat_xyzw(R: np.ndarray) -> list[float]:
    """(3, 3) rotation -> unit quaternion [qx, qy, qz, qw] (Shepperd's method)."""
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    qa = np.array(q)
    return [float(x) for x in qa / np.linalg.norm(qa)]


def png_bytes(arr: np.ndarray) -> bytes:
    """uint8 (H, W, 3) or uint16 (H, W) array -> PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def jpeg_bytes(img: np.ndarray) -> bytes:
    """(H, W, 3) uint8 -> JPEG (quality 92)."""
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=92)
    return buf.getvalue()


def keyframe_parts(T: np.ndarray, t: int, img: np.ndarray, depth: np.ndarray,
                   conf: np.ndarray | None) -> dict[str, tuple[str, bytes, str]]:
    """The multipart parts of one keyframe upload (pose T_world_cam (4, 4), depth (H, W) m, 0 missing)."""
    meta = {"timestamp": 1000.0 + 0.5 * t, "session": "default",
            "camera": {"model": "pinhole", "width": W, "height": H, "fx": FOCAL, "fy": FOCAL, "cx": CX, "cy": CY},
            "pose": {"position": T[:3, 3].tolist(), "orientation_xyzw": quat_xyzw(T[:3, :3])},
            "depth_scale": DEPTH_SCALE}
    d16 = np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
    parts = {"meta": ("meta.json", json.dumps(meta).encode(), "application/json"),
             "image": ("image.jpg", jpeg_bytes(img), "image/jpeg"),
             "depth": ("depth.png", png_bytes(d16), "image/png")}
    if conf is not None:
        buf = io.BytesIO()
        np.save(buf, conf.astype(np.float32))
        parts["confidence"] = ("confidence.npy", buf.getvalue(), "application/octet-stream")
    return parts


def read_ply_points(path: Path) -> np.ndarray:
    """Binary little-endian PLY -> (N, 3) float64 vertex positions (any vertex properties)."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii", "replace").splitlines()
    n = 0
    props: list[tuple[str, str]] = []
    in_vertex = False
    types = {"float": "<f4", "float32": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1", "int": "<i4",
             "uint": "<u4", "short": "<i2", "ushort": "<u2", "char": "i1", "int32": "<i4"}
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n, in_vertex = int(parts[2]), True
        elif parts and parts[0] == "element":
            in_vertex = False
        elif in_vertex and parts and parts[0] == "property":
            props.append((parts[2], types[parts[1]]))
    if n == 0:
        return np.zeros((0, 3))
    arr = np.frombuffer(raw, dtype=np.dtype(props), count=n, offset=end)
    return np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)


def voxel_down(p: np.ndarray, voxel: float = 0.01) -> np.ndarray:
    """(N, 3) -> (M, 3) the mean point of each occupied ``voxel`` cell."""
    if len(p) == 0:
        return p
    keys = np.floor(p / voxel).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv)
    return np.stack([np.bincount(inv, p[:, k]) / cnt for k in range(3)], axis=1)


def gt_surface_points(poses: np.ndarray, depths: np.ndarray, max_depth: float = 4.0) -> np.ndarray:
    """The true surface seen by the frames: true depth (N, H, W) <= ``max_depth`` back-projected with the poses
    (N, 4, 4) at every 2nd pixel, 1 cm voxels -> (M, 3) world points."""
    vv, uu = np.mgrid[0:H:2, 0:W:2]
    rays = np.stack([(uu - CX) / FOCAL, (vv - CY) / FOCAL, np.ones_like(uu, dtype=float)], axis=-1).reshape(-1, 3)
    pts = []
    for T, d in zip(poses, depths, strict=True):
        z = d[0:H:2, 0:W:2].reshape(-1)
        m = np.isfinite(z) & (z <= max_depth)
        pts.append((rays[m] * z[m, None]) @ T[:3, :3].T + T[:3, 3])
    return voxel_down(np.concatenate(pts), 0.01)


def score(scene: Scene, pts: np.ndarray, gt_tree: cKDTree | None, n_gt: int) -> dict[str, float]:
    """Precision@3cm (%), mean / median error (cm) of map points (N, 3), recall@3cm (%) of the true surface."""
    if len(pts) == 0:
        return {"points": 0, "precision": 0.0, "mean_cm": float("nan"), "median_cm": float("nan"), "recall": 0.0}
    p = voxel_down(pts, 0.01)
    err = scene.distance(p)
    out = {"points": len(p), "precision": float(100 * np.mean(err < 0.03)),
           "mean_cm": float(100 * err.mean()), "median_cm": float(100 * np.median(err))}
    if gt_tree is not None:
        dist, _ = cKDTree(p).query(gt_tree.data, k=1, distance_upper_bound=0.03)
        out["recall"] = float(100 * np.mean(np.isfinite(dist)))
    return out


KEEP_DIAGNOSTICS = ("frame_scales", "frame_opt", "frames_solved", "frame_matches", "frame_opt_gain", "d_max",
                    "confidence_threshold", "confidence_cut_share", "fused_fraction", "frame_resolve",
                    "common_pinned")


def slim_diagnostics(diag: dict[str, Any] | None) -> dict[str, Any] | None:
    """The parts of a submap's diagnostics kept in the JSON: scales, matches, filters, what the depth correction
    did and why (timings, coefficients and per-pixel statistics dropped)."""
    if not diag:
        return diag
    out = {k: diag.get(k) for k in KEEP_DIAGNOSTICS if k in diag}
    if isinstance(diag.get("denoise"), dict):
        out["denoise_applied"] = diag["denoise"].get("applied")
    dc = diag.get("depth_correction")
    if isinstance(dc, dict):
        out["depth_correction"] = {"mode": dc.get("mode"), "applied": dc.get("applied"), "reason": dc.get("reason"),
                                   "accepted": dc.get("accepted"), "log_scale": dc.get("log_scale"),
                                   "common_reason": (dc.get("common") or {}).get("reason"),
                                   "common_theta": (dc.get("common") or {}).get("theta"),
                                   "common": {k: (dc.get("common") or {}).get(k)
                                              for k in ("std", "jackknife_std", "z", "moved", "heldout_cost",
                                                        "model", "shift_reason", "shift_theta", "shift_std",
                                                        "d_ref")},
                                   "inv_shift": (dc.get("inv_shift") or [None])[0]}
    return out


def _rounded(x: Any) -> Any:
    """``x`` with every float rounded to 7 significant digits (lists and dicts walked)."""
    if isinstance(x, float):
        return float(f"{x:.7g}")
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


def write_json(path: Path, meta: dict[str, Any], results: list[dict[str, Any]]) -> None:
    """The run's meta, cell table and every run (submap diagnostics slimmed), compact."""
    runs = []
    for r in results:
        r = dict(r)
        for cfg in ("full", "direct"):
            if cfg in r:
                r[cfg] = {**r[cfg], "submaps": [{**sm, "diagnostics": slim_diagnostics(sm.get("diagnostics"))}
                                                for sm in r[cfg].get("submaps", [])]}
        runs.append(r)
    body = _rounded({"meta": meta, "cells": cell_rows(results), "runs": runs})
    path.write_text(json.dumps(body, separators=(",", ":")))


def run_map(client: ScarfClient, name: str, config: dict[str, Any], scene: Scene, images: list[np.ndarray],
            cor: Corrupted, work: Path, gt_tree: cKDTree, timeout_s: float) -> dict[str, Any]:
    """Upload every frame into a new map with ``config``, flush, wait, download and score the map and its
    submaps. Returns the scores, the per-submap records (scale, diagnostics, own score) and the time."""
    t0 = time.monotonic()
    map_id = client.create_map(name, config)["map_id"]
    for t, T in enumerate(scene.poses):
        conf = cor.confidence[t] if cor.confidence is not None else None
        client.put_keyframe(map_id, f"kf-{t:06d}", keyframe_parts(T, t, images[t], cor.depth[t], conf))
    client.flush(map_id)
    status = client.wait_idle(map_id, timeout=timeout_s, poll=1.0)
    ply = work / f"{map_id}.ply"
    client.download_map(map_id, ply, voxel_size=0.01)
    res: dict[str, Any] = {"map_id": map_id, **score(scene, read_ply_points(ply), gt_tree, len(gt_tree.data))}
    res["seconds"] = round(time.monotonic() - t0, 1)
    res["submap_states"] = status.get("submaps")
    subs = []
    for sm in client.submaps(map_id):
        rec = {k: sm.get(k) for k in ("submap_id", "keyframe_ids", "scale", "state", "point_count", "error",
                                      "diagnostics")}
        if sm.get("state") == "done":
            sp = work / f"{map_id}-{sm['submap_id']}.ply"
            client.download_submap(map_id, sm["submap_id"], sp)
            rec["score"] = score(scene, read_ply_points(sp), None, 0)
            sp.unlink()
        subs.append(rec)
    res["submaps"] = subs
    ply.unlink()
    client.delete_map(map_id)
    return res


# --------------------------------------------------------------------------------------------- tables

def cell_rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (kind, model): mean and worst seed of full and direct (precision %, mean error cm,
    recall %)."""
    rows = []
    for kind in KINDS:
        for model in MODELS + CONTROLS:
            rs = [r for r in results if r["kind"] == kind and r["model"] == model and "full" in r]
            if not rs:
                continue
            row: dict[str, Any] = {"kind": kind, "model": model, "seeds": [r["seed"] for r in rs]}
            for cfg in ("full", "direct"):
                if not all(cfg in r for r in rs):  # a run with --rows full
                    continue
                prec = np.array([r[cfg]["precision"] for r in rs])
                mean_cm = np.array([r[cfg]["mean_cm"] for r in rs])
                rec = np.array([r[cfg].get("recall", float("nan")) for r in rs])
                row[cfg] = {"precision_mean": float(prec.mean()), "precision_worst": float(prec.min()),
                            "worst_seed": int(rs[int(np.argmin(prec))]["seed"]),
                            "mean_cm_mean": float(np.nanmean(mean_cm)), "mean_cm_worst": float(np.nanmax(mean_cm)),
                            "recall_mean": float(np.nanmean(rec))}
            rows.append(row)
    return rows


def scale_errors(run: dict[str, Any]) -> dict[str, float]:
    """From the full map's submap records: per frame the engine's correction c = frame scale x submap scale
    against the injected scale s; mean |log s| (before), mean |log(s c)| (after), the mean over submaps of the
    |mean log(s c)| of its frames (what is left common to a submap), all in %, and counts of what the engine
    did (depth corrections applied, frames whose scale stayed exactly 1, submaps with frame opt not 'ok')."""
    s_true = np.array(run["true_scales"])
    before, after, common = [], [], []
    corrected = unsolved = frames = not_ok = 0
    for sm in run["full"]["submaps"]:
        diag = sm.get("diagnostics") or {}
        fs = diag.get("frame_scales")
        if sm.get("state") != "done" or not fs:
            continue
        idx = [int(k.rsplit("-", 1)[1]) for k in sm["keyframe_ids"]]
        res = np.log(s_true[idx] * np.array(fs) * float(sm["scale"]))
        before += list(np.abs(np.log(s_true[idx])))
        after += list(np.abs(res))
        common.append(abs(float(res.mean())))
        frames += len(fs)
        unsolved += int(np.sum(np.array(fs) == 1.0))
        not_ok += int(diag.get("frame_opt") != "ok")
        dc = diag.get("depth_correction") or {}
        corrected += int(np.sum(dc.get("accepted") or [])) if dc.get("applied") else 0
    if not frames:
        return {}
    return {"before_pct": 100 * float(np.mean(before)), "after_pct": 100 * float(np.mean(after)),
            "after_worst_pct": 100 * float(np.max(after)), "submap_common_pct": 100 * float(np.mean(common)),
            "frames": frames, "frames_at_1": unsolved, "depth_corrected_frames": corrected,
            "submaps_frame_opt_not_ok": not_ok}


def markdown(results: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    """The tables: per cell mean / worst of full vs direct; every run where full is worse than direct (by
    precision) or below 85 % precision."""
    rows = cell_rows(results)
    lines = [f"Independent black-box check: {meta['scenes']} scenes, {meta['frames']} frames each, seeds "
             f"{meta['seed_list']}, {meta['elapsed_s'] / 60:.0f} min ({meta['date']}).", "",
             "| kind | error model | seeds | full prec. mean / worst (seed) | direct prec. mean / worst (seed) | "
             "full mean err. cm mean / worst | direct mean err. cm mean / worst | recall full / direct |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, d = r["full"], r["direct"]
        lines.append(
            f"| {r['kind']} | {r['model']} | {len(r['seeds'])} | {f['precision_mean']:.1f} / "
            f"{f['precision_worst']:.1f} ({f['worst_seed']}) | {d['precision_mean']:.1f} / "
            f"{d['precision_worst']:.1f} ({d['worst_seed']}) | {f['mean_cm_mean']:.2f} / {f['mean_cm_worst']:.2f} | "
            f"{d['mean_cm_mean']:.2f} / {d['mean_cm_worst']:.2f} | {f['recall_mean']:.1f} / {d['recall_mean']:.1f} |")
    done = [r for r in results if "full" in r]
    if done:
        fp = np.array([r["full"]["precision"] for r in done])
        dp = np.array([r["direct"]["precision"] for r in done])
        lines += ["", f"All {len(done)} runs: full precision mean {fp.mean():.2f} % (worst {fp.min():.1f}), "
                      f"direct {dp.mean():.2f} % (worst {dp.min():.1f}); full better in "
                      f"{int(np.sum(fp > dp))}, worse in {int(np.sum(fp < dp))}."]
    lines += ["", "Runs where full is worse than direct (precision) or below 85 %:", "",
              "| kind | model | seed | texture | full prec. | direct prec. | full mean cm | direct mean cm |",
              "|---|---|---|---|---|---|---|---|"]
    for r in done:
        if r["full"]["precision"] < r["direct"]["precision"] or r["full"]["precision"] < 85.0:
            lines.append(f"| {r['kind']} | {r['model']} | {r['seed']} | {r['texture']} | "
                         f"{r['full']['precision']:.1f} | {r['direct']['precision']:.1f} | "
                         f"{r['full']['mean_cm']:.2f} | {r['direct']['mean_cm']:.2f} |")
    lines += ["", "Per-frame scale error of the full map from its submap records, |log(s c)| in % with s the "
              "injected scale (affine_warp: its geometric mean over the frame) and c = frame scale x submap "
              "scale (mean over the cell's frames; before = |log s|); 'common' = the mean over submaps of "
              "|mean log(s c)| of its frames; frames at exactly 1 and frames with a depth correction applied:",
              "", "| kind | model | before | after (worst frame) | common | frames at 1 | depth-corrected |",
              "|---|---|---|---|---|---|---|"]
    for kind in KINDS:
        for model in MODELS + CONTROLS:
            es = [scale_errors(r) for r in done if r["kind"] == kind and r["model"] == model]
            es = [e for e in es if e]
            if not es:
                continue
            nf = sum(e["frames"] for e in es)
            lines.append(f"| {kind} | {model} | {np.mean([e['before_pct'] for e in es]):.2f} | "
                         f"{np.mean([e['after_pct'] for e in es]):.2f} "
                         f"({max(e['after_worst_pct'] for e in es):.1f}) | "
                         f"{np.mean([e['submap_common_pct'] for e in es]):.2f} | "
                         f"{sum(e['frames_at_1'] for e in es)} of {nf} | "
                         f"{sum(e['depth_corrected_frames'] for e in es)} of {nf} |")
    failed = [r for r in results if "error" in r]
    if failed:
        lines += ["", "Scenes that did not complete: " + ", ".join(
            f"{r['kind']}/{r['model']}/s{r['seed']} ({r['error']})" for r in failed)]
    return "\n".join(lines) + "\n"


def _git_commit() -> str:
    """The checkout's HEAD commit (empty when git is unavailable)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def main(argv: list[str] | None = None) -> int:
    """Render, corrupt, map (full and direct) and score every (kind, model, seed); write JSON and markdown."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--time-budget", type=float, default=0.0, help="s; 0 = none: no new scene after this")
    ap.add_argument("--map-timeout", type=float, default=900.0)
    ap.add_argument("--from-json", type=Path, default=None, help="only rewrite the markdown of a finished run")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                    help="a MapConfig field of the full config (repeatable), e.g. frame_scale_anchor_sigma=0.1")
    ap.add_argument("--rows", default="full,direct", help="configs to map: full, direct or both")
    args = ap.parse_args(argv)
    for item in args.set:
        key, _, value = item.partition("=")
        FULL_CONFIG[key] = json.loads(value)
    rows = [r for r in args.rows.split(",") if r]
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.from_json is not None:
        saved = json.loads(args.from_json.read_text())
        write_json(out / "independent_heldout.json", saved["meta"], saved["runs"])
        md = markdown(saved["runs"], saved["meta"])
        (out / "independent_heldout.md").write_text(md)
        print(md)
        return 0
    work = out / "work"
    work.mkdir(exist_ok=True)
    data = out / "data"
    shutil.rmtree(data, ignore_errors=True)
    kinds = [k for k in args.kinds.split(",") if k]
    models = [m for m in args.models.split(",") if m]
    seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    port = free_port()
    proc = start_server(data, port, SCARF_EMBEDDED_WORKERS="1")
    client = ScarfClient(f"http://127.0.0.1:{port}", timeout=120.0)
    results: list[dict[str, Any]] = []
    t_start = time.monotonic()
    meta: dict[str, Any] = {"frames": args.frames, "seed_list": seeds, "kinds": kinds, "models": models,
                            "size": [W, H], "focal": FOCAL, "full_config": FULL_CONFIG,
                            "direct_config": DIRECT_CONFIG, "command": " ".join(sys.argv),
                            "commit": _git_commit()}
    try:
        for seed in seeds:  # seeds outermost: a cut-short run still covers every cell
            for kind in kinds:
                for model in models:
                    if args.time_budget and time.monotonic() - t_start > args.time_budget:
                        raise TimeoutError("time budget spent")
                    t0 = time.monotonic()
                    scene = build_scene(kind, seed, args.frames)
                    rendered = [scene.render(T) for T in scene.poses]
                    images = [r[0] for r in rendered]
                    depths = np.stack([r[1] for r in rendered])
                    cor = corrupt(model, depths, seed)
                    gt_tree = cKDTree(gt_surface_points(scene.poses, depths))
                    rec: dict[str, Any] = {"kind": kind, "model": model, "seed": seed, "texture": scene.texture,
                                           "true_scales": [round(float(x), 4) for x in cor.scales],
                                           "model_notes": cor.notes, "min_depth": float(depths.min()),
                                           "median_depth": float(np.median(depths)),
                                           "render_s": round(time.monotonic() - t0, 1)}
                    try:
                        for cfg_name, cfg in (("full", FULL_CONFIG), ("direct", DIRECT_CONFIG)):
                            if cfg_name not in rows:
                                continue
                            rec[cfg_name] = run_map(client, f"{kind}-{model}-{seed}-{cfg_name}", cfg, scene,
                                                    images, cor, work, gt_tree, args.map_timeout)
                    except Exception as e:  # a failed scene is reported, the run goes on
                        rec["error"] = f"{type(e).__name__}: {e}"[:300]
                        rec.pop("full", None)
                    results.append(rec)
                    f, d = rec.get("full", {}), rec.get("direct", {})
                    print(f"{kind:8s} {model:12s} s{seed} {scene.texture:5s} full {f.get('precision', 0):5.1f}% "
                          f"{f.get('mean_cm', 0):5.2f}cm  direct {d.get('precision', 0):5.1f}% "
                          f"{d.get('mean_cm', 0):5.2f}cm  ({time.monotonic() - t0:.0f} s){rec.get('error', '')}",
                          flush=True)
                    meta.update(scenes=len(results), elapsed_s=time.monotonic() - t_start,
                                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
                    write_json(out / "independent_heldout.json", meta, results)
    except (TimeoutError, KeyboardInterrupt) as e:
        print(f"stopped: {e}", flush=True)
    finally:
        client.close()
        stop_server(proc)
        shutil.rmtree(data, ignore_errors=True)
    meta.update(scenes=len(results), elapsed_s=time.monotonic() - t_start,
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    write_json(out / "independent_heldout.json", meta, results)
    if set(rows) >= {"full", "direct"}:  # the tables compare the two
        md = markdown(results, meta)
        (out / "independent_heldout.md").write_text(md)
        print(md)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
