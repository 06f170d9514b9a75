"""The ``mvs`` depth backend: classical plane-sweep multi-view stereo on the known poses (torch).

Poses are camera-to-world ``T_world_cam`` (4, 4), OpenCV axes, in pose units (metres in the service);
depth is z-depth in the same units.

**Neighbours** (``select_neighbours``): per reference frame, up to ``neighbours`` source frames
whose optical axis is within ``max_view_angle_deg`` of the reference's, spread over the range of
baselines (the nearest useful one, the widest one, evenly in between): a short baseline sees near
surfaces, a wide one gives precise depth for far ones. "Useful": at least ``MIN_BASELINE`` (pose
units) and at least ``MIN_BASELINE_RATIO`` of the widest candidate's baseline.

**Depth range** (per reference; ``f`` = mean focal length in pixels, ``w`` = image width,
``b_min``/``b_max`` = smallest/largest baseline of the neighbours used):
``near = f b_min / (NEAR_DISPARITY_FRACTION w)`` (nearer than that the nearest neighbour's
disparity exceeds that fraction of the image and the views barely overlap),
``far = min(f b_max / MIN_DISPARITY_PX, MAX_DEPTH_BASELINES b_max)`` (below half a pixel of
disparity in the widest pair the depth is unobservable). The old range took ``near`` from the
median (i.e. widest) baseline, ``f b / (0.5 w)``: 0.9-2.8 m on 7-Scenes, so every nearer surface was
lost. Explicit ``min_depth``/``max_depth`` (e.g. a fixed near limit of 0.1 m) override either end.
The range is scale-free: poses x10 give depths x10.

**Sweep, coarse to fine**, uniform in inverse depth: a coarse level of ``num_depths``
fronto-parallel planes over the whole range, scored with the neighbours whose disparity step per
plane is at most ``COARSE_MAX_STEP_PX`` (always at least the nearest; a wide baseline stepping tens
of pixels per plane only adds aliasing noise), then ``refine_levels`` levels of ``refine_depths``
per-pixel hypotheses spanning +-1.5 steps of the previous level around its winner, the last with
every neighbour. Cost: ``num_depths`` x (coarse neighbours) + ``refine_levels`` x ``refine_depths``
x ``neighbours`` warps per frame. Score: mean ZNCC over a ``window`` x ``window`` patch (box filters
by running sums) over the neighbours that see the point; winner-take-all with a parabola fit on the
three scores around the peak.

**Confidence** in [0, 1], higher = more likely correct: ``max(final peak ZNCC, 0) * sharpness *
precision * agreement``: sharpness is the softmax mass (temperature ``SOFTMAX_TEMPERATURE``) of the
coarse peak and its two neighbouring planes (uniqueness over the whole range), precision
``min(1, CONSISTENCY_REL_TOL / sigma)`` with ``sigma = DISPARITY_PRECISION_PX / parallax`` the
expected relative depth error from the pixel's best triangulating neighbour (``log_depth_parallax``:
far surfaces and short baselines score low), agreement the share of the checkable views that agree in
the consistency check. 0 where invalid: no neighbour sees the pixel, textureless patch, peak ZNCC <=
``MIN_PEAK_ZNCC``, coarse peak at the first or last plane, final peak at the edge of its window,
matching confidence below ``CONFIDENCE_FLOOR``, ``sigma`` above ``MAX_DEPTH_SIGMA_REL`` (the
baselines are too short for that depth), or rejected by the multi-view consistency check
(``consistency_filter``; rule in ``MVSDepth``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F  # noqa: N812

from scarf_service.engine.depth.base import DepthPrediction
from scarf_service.errors import ConfigError, GeometryError, InvalidInputError

#: The near plane: where the nearest neighbour's disparity is this fraction of the image width.
NEAR_DISPARITY_FRACTION = 0.75
MIN_DISPARITY_PX = 0.5
MAX_DEPTH_BASELINES = 100.0
#: Neighbours closer than this (pose units) to the reference camera carry no parallax.
MIN_BASELINE = 1e-3
#: A neighbour is useful only with at least this share of the widest candidate's baseline (a tiny one
#: would set the near plane at a few baselines and spend the coarse planes on sub-pixel steps).
MIN_BASELINE_RATIO = 0.1
#: A neighbour takes part in a sweep level only if its disparity changes by at most this many pixels
#: from one plane to the next (the nearest neighbour always does; the last level uses all).
COARSE_MAX_STEP_PX = 4.0
#: Patches whose intensity standard deviation is below this (intensity in [0, 1]) are textureless.
MIN_PATCH_STD = 2.0 / 255.0
SOFTMAX_TEMPERATURE = 0.05
#: A pixel whose best mean ZNCC is not above this has no reliable match (invalid).
MIN_PEAK_ZNCC = 0.0
#: Absolute confidence floor: a pixel whose matching confidence (final peak ZNCC x coarse softmax
#: sharpness, before the consistency check) is below this gets confidence 0 (and no depth). Measured on
#: one 6-frame batch each (252 px, ``bench.mvs_bench`` frames): 1.3 % (room) / 2.5 % (7-Scenes) of the
#: matched pixels are below it, and only 4 % / 20 % of those are within 10 % of the true depth, against
#: 92 % / 61 % of the pixels above it.
CONFIDENCE_FLOOR = 0.1
#: Consistency check: depths agree when within this relative difference (of the depth in the other view).
CONSISTENCY_REL_TOL = 0.02
#: A view whose own depth at the projection is smaller than (1 - this) x the projected depth sees a
#: surface in front of the point: it is occluding (cannot confirm or refute), not disagreeing.
OCCLUSION_MARGIN = 0.1
#: Precision of a match along the epipolar line (pixels of the processing grid): what ZNCC with the
#: parabola fit resolves on real images (blur, JPEG, exposure); the synthetic scenes do better.
DISPARITY_PRECISION_PX = 0.5
#: Parallax limit: the expected relative depth error of a pixel is ``DISPARITY_PRECISION_PX / s`` with ``s``
#: the largest shift (pixels per unit of log-depth) of its projection into a neighbour that sees it
#: (``log_depth_parallax``). Above this limit the baselines are too short for the pixel's depth (a far
#: surface, or neighbours that barely moved): it is dropped, as the 2 % consistency check cannot tell a
#: right depth from a wrong one there; below it the confidence is scaled by
#: ``min(1, CONSISTENCY_REL_TOL / expected error)``.
MAX_DEPTH_SIGMA_REL = 0.04
#: Output pixels x planes processed at once: small on CPU (cache-resident temporaries; measured
#: 2.3x faster than whole-volume chunks at 252 px), large on GPU (~20 floats each).
CHUNK_ELEMENTS = {"cpu": 100_000, "cuda": 8_000_000}


def _to_gray(images: np.ndarray, device: torch.device) -> torch.Tensor:
    """(N, h, w, 3) uint8 RGB -> (N, 1, h, w) float32 luma in [-0.5, 0.5] (centred: the running sums of
    the ZNCC moments keep more precision)."""
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device).float().div_(255.0)
    g = 0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]
    return g[:, None] - 0.5


def select_neighbours(T_world_cam: np.ndarray, count: int, max_angle_deg: float = 25.0) -> list[list[int]]:
    """For each frame of (N, 4, 4) poses, up to ``count`` source frames, ordered by increasing baseline.

    Preferred: the useful frames (baseline > ``MIN_BASELINE`` and >= ``MIN_BASELINE_RATIO`` x the
    widest) whose optical axis is within ``max_angle_deg`` of the reference's, picked evenly over their
    baseline-sorted list (the nearest and the widest always, when ``count`` >= 2). If too few, the
    remaining frames at a non-zero baseline fill up by smallest axis angle. Frames within
    ``MIN_BASELINE`` of the reference (no parallax) are never used."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    C = T[:, :3, 3]
    z = T[:, :3, 2]
    base = np.linalg.norm(C[:, None] - C[None], axis=-1)  # (N, N)
    angle = np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0)))
    out = []
    for i in range(len(T)):
        cand = [j for j in range(len(T)) if j != i and base[i, j] > MIN_BASELINE]
        close = sorted((j for j in cand if angle[i, j] <= max_angle_deg), key=lambda j: base[i, j])
        if close:
            widest = base[i, close[-1]]
            close = [j for j in close if base[i, j] >= MIN_BASELINE_RATIO * widest]
        if len(close) > count:
            pick = np.unique(np.round(np.linspace(0, len(close) - 1, count)).astype(int))
            close = [close[k] for k in pick]
        rest = sorted((j for j in cand if j not in close), key=lambda j: angle[i, j])
        chosen = (close + rest)[:count]
        out.append(sorted(chosen, key=lambda j: base[i, j]))
    return out


def log_depth_parallax(depth: torch.Tensor, K_ref: np.ndarray, K_srcs: list[np.ndarray],
                       T_src_ref: list[np.ndarray]) -> torch.Tensor:
    """Parallax of each pixel of a reference depth map (h, w) (pose units, 0 = invalid): the largest image
    shift, in pixels per unit of log-depth (``|d p_k / d ln z|``), of the point's projection into a source
    camera k (intrinsics ``K_srcs`` (3, 3), ``T_src_ref`` (4, 4) reference-to-source) that sees it in front
    and inside its image (sources share the reference's size). A depth change of x % moves the match by
    ``x / 100 * parallax`` pixels, so the expected relative depth error is
    ``DISPARITY_PRECISION_PX / parallax``. Returns (h, w) float32 (0 where invalid or seen by no source).
    Far surfaces and short baselines give small values."""
    h, w = depth.shape
    dev = depth.device
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)
    rays = torch.from_numpy(np.linalg.inv(K_ref)).float().to(dev) @ pix  # (3, hw), z = 1
    z = depth.reshape(1, -1)
    best = torch.zeros(h * w, device=dev)
    for K_s, T_sr in zip(K_srcs, T_src_ref, strict=True):
        a = torch.from_numpy(K_s @ T_sr[:3, :3]).float().to(dev) @ rays  # d p / d z
        p = z * a + torch.from_numpy(K_s @ T_sr[:3, 3]).float().to(dev)[:, None]
        zs = p[2]
        front = zs > 1e-6
        zs = torch.where(front, zs, torch.ones_like(zs))
        us, vs = p[0] / zs, p[1] / zs
        inside = front & (us >= -0.5) & (us <= w - 0.5) & (vs >= -0.5) & (vs <= h - 0.5)
        du = (a[0] * zs - p[0] * a[2]) / (zs * zs)  # d u / d z
        dv = (a[1] * zs - p[1] * a[2]) / (zs * zs)
        shift = z[0] * torch.sqrt(du * du + dv * dv)
        best = torch.where(inside & (z[0] > 0), torch.maximum(best, shift), best)
    return best.reshape(h, w)


def _sample_depth(depth: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear sample of a depth map (h, w) (0 = invalid) at pixel coordinates ``u``, ``v`` (M,) (pixel
    centres at integers), weighting only the valid taps; 0 where no tap is valid or outside."""
    h, w = depth.shape
    x0 = np.floor(u).astype(np.int64)
    y0 = np.floor(v).astype(np.int64)
    fx = (u - x0).astype(np.float32)
    fy = (v - y0).astype(np.float32)
    acc = np.zeros(u.shape, np.float32)
    wsum = np.zeros(u.shape, np.float32)
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        x, y = x0 + dx, y0 + dy
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        d = np.zeros(u.shape, np.float32)
        d[ok] = depth[y[ok], x[ok]]
        wt = np.where(d > 0, wt, 0.0).astype(np.float32)
        acc += wt * d
        wsum += wt
    return np.where(wsum > 1e-6, acc / np.maximum(wsum, 1e-6), 0.0).astype(np.float32)


def consistency_counts(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, *,
                       rel_tol: float = CONSISTENCY_REL_TOL, occlusion_margin: float = OCCLUSION_MARGIN
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Multi-view geometric check of a batch of depth maps (N, h, w) (pose units, 0 = invalid), K (N, 3, 3),
    camera-to-world poses (N, 4, 4).

    Every valid pixel of frame i is back-projected, moved into every other frame j and projected; j's
    depth there (``_sample_depth``) is compared with the point's z in j. Returns per pixel (each (N, h, w)
    int32): ``agree`` = number of other views whose depth is within ``rel_tol`` (relative to the point's z
    in j), ``checkable`` = number of other views that see the point in their image, in front, with a valid
    depth there, and are not occluding (their depth is not below (1 - ``occlusion_margin``) x z: a nearer
    surface hides the point from j, which then says nothing about it). A view whose depth is farther, or
    only slightly nearer, than the point disagrees (it sees through where i puts a surface)."""
    D = np.asarray(depth, np.float32)
    n, h, w = D.shape
    T = np.asarray(T_world_cam, np.float64)
    Kd = np.asarray(K, np.float64)
    Tcw = np.linalg.inv(T)
    v, u = np.mgrid[0:h, 0:w]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], 0).astype(np.float64)  # (3, hw)
    agree = np.zeros((n, h, w), np.int32)
    checkable = np.zeros((n, h, w), np.int32)
    for i in range(n):
        di = D[i].ravel()
        sel = np.flatnonzero(di > 0)
        if not len(sel):
            continue
        X = (np.linalg.inv(Kd[i]) @ pix[:, sel]) * di[sel]  # (3, m) camera i
        a_i = np.zeros(len(sel), np.int32)
        c_i = np.zeros(len(sel), np.int32)
        for j in range(n):
            if j == i:
                continue
            T_ji = Tcw[j] @ T[i]
            Xj = T_ji[:3, :3] @ X + T_ji[:3, 3:4]
            z = Xj[2]
            front = z > 1e-9
            zs = np.where(front, z, 1.0)
            p = Kd[j] @ Xj
            uj, vj = p[0] / zs, p[1] / zs
            inside = front & (uj >= -0.5) & (uj <= w - 0.5) & (vj >= -0.5) & (vj <= h - 0.5)
            dj = np.zeros(len(sel), np.float32)
            dj[inside] = _sample_depth(D[j], uj[inside], vj[inside])
            seen = inside & (dj > 0)
            occluding = seen & (dj < (1.0 - occlusion_margin) * z)
            a_i += (seen & (np.abs(dj - z) <= rel_tol * z)).astype(np.int32)
            c_i += (seen & ~occluding).astype(np.int32)
        agree[i].ravel()[sel] = a_i
        checkable[i].ravel()[sel] = c_i
    return agree, checkable


def consistency_filter(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, min_views: int = 2
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The keep rule of the consistency check on a batch of depth maps (N, h, w) (pose units, 0 = invalid),
    K (N, 3, 3), camera-to-world poses (N, 4, 4): a valid pixel is kept iff
    ``agree >= max(1, min(min_views, checkable))`` (``consistency_counts``). Returns keep (N, h, w) bool
    and the agreement share ``agree / checkable`` (N, h, w) float32 in [0, 1] (0 where invalid)."""
    agree, checkable = consistency_counts(depth, K, T_world_cam)
    valid = np.asarray(depth) > 0
    keep = valid & (agree >= np.maximum(1, np.minimum(int(min_views), checkable)))
    share = np.where(valid, agree / np.maximum(checkable, 1), 0.0).astype(np.float32)
    return keep, share


def _running_sum(x: torch.Tensor, r: int, dim: int) -> torch.Tensor:
    """Sum of ``x`` over ``[i - r, i + r]`` along ``dim`` (zeros beyond the ends), same shape as ``x``:
    one cumulative sum and one subtraction, whatever the window."""
    n = x.shape[dim]
    if r == 0:
        return x.clone()
    if 2 * r + 1 >= n:
        return _running_sum_small(x, r, dim)
    c = torch.cumsum(x, dim=dim)
    out = torch.empty_like(c)
    # first r + 1 outputs: prefix sums up to i + r
    out.narrow(dim, 0, r + 1).copy_(c.narrow(dim, r, r + 1))
    # interior: c[i + r] - c[i - r - 1]
    m = n - 2 * r - 1
    torch.sub(c.narrow(dim, 2 * r + 1, m), c.narrow(dim, 0, m), out=out.narrow(dim, r + 1, m))
    # last r outputs: total - c[i - r - 1]
    total = c.narrow(dim, n - 1, 1)
    torch.sub(total, c.narrow(dim, n - 2 * r - 1, r), out=out.narrow(dim, n - r, r))
    return out


def _running_sum_small(x: torch.Tensor, r: int, dim: int) -> torch.Tensor:
    """``_running_sum`` for windows at least as long as the axis (shifted additions)."""
    n = x.shape[dim]
    pad = (r, r, 0, 0) if dim == -1 else (0, 0, r, r)
    xp = F.pad(x, pad)
    acc = xp.narrow(dim, 0, n).clone()
    for k in range(1, 2 * r + 1):
        acc += xp.narrow(dim, k, n)
    return acc


class MVSDepth:
    """Plane-sweep MVS over the batch's known poses, with a multi-view consistency check.

    ``num_depths`` coarse planes (inverse-depth sampling) between ``min_depth`` and ``max_depth``
    (pose units; None = from the poses, see the module docstring), then ``refine_levels`` levels of
    ``refine_depths`` per-pixel hypotheses; ``neighbours`` source frames per reference, ZNCC ``window``
    (odd, pixels), ``device`` cpu|cuda|auto, ``max_view_angle_deg`` the largest optical axis angle of a
    preferred source frame. ``confidence_floor``: matching confidences below it become 0.
    ``max_depth_sigma_rel``: the parallax limit (``MAX_DEPTH_SIGMA_REL``; 0 = off): a pixel whose expected
    relative depth error ``DISPARITY_PRECISION_PX / log_depth_parallax`` exceeds it is dropped (its baselines
    are too short for its depth), the others' confidence is scaled by ``min(1, CONSISTENCY_REL_TOL / error)``.

    Consistency check (``consistency_views`` >= 1; 0 = off), on the floored depth maps of the whole
    batch (``consistency_counts``): a pixel with ``agree`` agreeing and ``checkable`` checkable other
    views is kept iff ``agree >= max(1, min(consistency_views, checkable))``: normally
    ``consistency_views`` other views must agree; where fewer views can check the point (it leaves their
    image, they have no depth there, or they are occluding: their depth is much smaller), all of those
    must agree, and at least one always must (a 2-frame batch: the other frame). So an occluder in one
    view does not remove a correct pixel that the remaining views confirm, and a pixel that no other view
    can check is dropped (nothing supports it).
    """

    name = "mvs"

    def __init__(
        self,
        num_depths: int = 96,
        min_depth: float | None = None,
        max_depth: float | None = None,
        neighbours: int = 3,
        window: int = 15,
        device: str = "cpu",
        max_view_angle_deg: float = 25.0,
        refine_depths: int = 12,
        refine_levels: int = 2,
        consistency_views: int = 2,
        confidence_floor: float = CONFIDENCE_FLOOR,
        max_depth_sigma_rel: float = MAX_DEPTH_SIGMA_REL,
    ) -> None:
        if num_depths < 3:
            raise ConfigError(f"num_depths must be >= 3, got {num_depths}")
        if refine_levels < 0 or (refine_levels and refine_depths < 3):
            raise ConfigError(f"need refine_levels >= 0 and refine_depths >= 3, got {refine_levels}, {refine_depths}")
        if window < 1 or window % 2 == 0:
            raise ConfigError(f"window must be a positive odd number of pixels, got {window}")
        if neighbours < 1:
            raise ConfigError(f"neighbours must be >= 1, got {neighbours}")
        if consistency_views < 0:
            raise ConfigError(f"consistency_views must be >= 0, got {consistency_views}")
        if not 0 <= confidence_floor < 1:
            raise ConfigError(f"confidence_floor must be in [0, 1), got {confidence_floor}")
        if not max_depth_sigma_rel >= 0:
            raise ConfigError(f"max_depth_sigma_rel must be >= 0 (0 = no parallax limit), got {max_depth_sigma_rel}")
        if min_depth is not None and max_depth is not None and not 0 < min_depth < max_depth:
            raise ConfigError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.num_depths = int(num_depths)
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.neighbours = int(neighbours)
        self.window = int(window)
        self.max_view_angle_deg = float(max_view_angle_deg)
        self.refine_depths = int(refine_depths)
        self.refine_levels = int(refine_levels)
        self.consistency_views = int(consistency_views)
        self.confidence_floor = float(confidence_floor)
        self.max_depth_sigma_rel = float(max_depth_sigma_rel)
        self.device = torch.device(device)

    def depth_range(self, K: np.ndarray, width: int, baselines: Sequence[float]) -> tuple[float, float]:
        """(near, far) depth in pose units for a reference with intrinsics ``K`` (3, 3), image ``width``
        and the ``baselines`` (pose units) of its neighbours; explicit ``min_depth``/``max_depth`` win."""
        f = 0.5 * float(K[0, 0] + K[1, 1])
        b_min, b_max = float(min(baselines)), float(max(baselines))
        lo = f * b_min / (NEAR_DISPARITY_FRACTION * width)
        hi = min(f * b_max / MIN_DISPARITY_PX, MAX_DEPTH_BASELINES * b_max)
        lo = self.min_depth if self.min_depth is not None else lo
        hi = self.max_depth if self.max_depth is not None else max(hi, 2.0 * lo)
        if not hi > lo:
            raise ConfigError(f"empty MVS depth range [{lo}, {hi}]")
        return lo, hi

    def _box(self, x: torch.Tensor) -> torch.Tensor:
        """Mean over the ``window`` x ``window`` patch around each pixel of (B, C, h, w), patches clipped
        at the border (separable running sums: O(1) per pixel)."""
        r = self.window // 2
        h, w = x.shape[-2:]
        total = _running_sum(_running_sum(x, r, -1), r, -2)
        # pixels inside the clipped patch: a product of per-axis counts
        iu = torch.arange(w, device=x.device)
        iv = torch.arange(h, device=x.device)
        cu = (torch.clamp(iu + r, max=w - 1) - torch.clamp(iu - r, min=0) + 1).to(x.dtype)
        cv = (torch.clamp(iv + r, max=h - 1) - torch.clamp(iv - r, min=0) + 1).to(x.dtype)
        return total / (cv[:, None] * cu[None, :])

    def _sweep(
        self,
        ref: torch.Tensor,
        srcs: list[torch.Tensor],
        K_ref: np.ndarray,
        K_srcs: list[np.ndarray],
        T_src_ref: list[np.ndarray],
        inv_depths: torch.Tensor,
    ) -> torch.Tensor:
        """Mean ZNCC score volume (D, h, w) of ``ref`` (1, 1, h, w) against ``srcs`` for inverse-depth
        hypotheses ``inv_depths`` (D, h, w) (1 / pose units); -1 where no source sees the point."""
        _, _, h, w = ref.shape
        dev = ref.device
        D = inv_depths.shape[0]
        mu_r = self._box(ref)
        var_r = (self._box(ref * ref) - mu_r * mu_r).clamp_min(0)
        v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                              torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)  # (3, hw)
        rays = torch.from_numpy(np.linalg.inv(K_ref)).float().to(dev) @ pix  # z = 1 rays
        score_sum = torch.zeros(D, h, w, device=dev)
        count = torch.zeros(D, h, w, device=dev)
        chunk = max(1, CHUNK_ELEMENTS.get(dev.type, CHUNK_ELEMENTS["cpu"]) // (h * w))
        for src, K_s, T_sr in zip(srcs, K_srcs, T_src_ref, strict=True):
            KR = torch.from_numpy(K_s @ T_sr[:3, :3]).float().to(dev)
            Kt = torch.from_numpy(K_s @ T_sr[:3, 3]).float().to(dev)
            a = KR @ rays  # (3, hw): projection of the ray direction
            for d0 in range(0, D, chunk):
                z = 1.0 / inv_depths[d0:d0 + chunk].reshape(-1, 1, h * w)  # (d, 1, hw)
                p = z * a[None] + Kt[None, :, None]  # (d, 3, hw)
                zs = p[:, 2]
                in_front = zs > 1e-6
                zs = torch.where(in_front, zs, torch.ones_like(zs))
                us, vs = p[:, 0] / zs, p[:, 1] / zs
                gy = (vs + 0.5) * (2.0 / src.shape[-2]) - 1.0
                gx = (us + 0.5) * (2.0 / src.shape[-1]) - 1.0
                inside = in_front & (gx.abs() <= 1) & (gy.abs() <= 1)
                grid = torch.stack([gx, gy], -1).reshape(-1, h, w, 2)
                nd = grid.shape[0]
                warped = F.grid_sample(src.expand(nd, -1, -1, -1), grid, mode="bilinear",
                                       padding_mode="border", align_corners=False)  # (d, 1, h, w)
                moments = self._box(torch.cat([warped, warped * warped, warped * ref], 1))
                mu_s = moments[:, :1]
                var_s = (moments[:, 1:2] - mu_s * mu_s).clamp_min(0)
                cov = moments[:, 2:3] - mu_s * mu_r
                zncc = (cov / torch.sqrt(var_r * var_s + 1e-12))[:, 0]
                ok = inside.reshape(nd, h, w) & (var_s[:, 0] > MIN_PATCH_STD**2)
                score_sum[d0:d0 + nd] += torch.where(ok, zncc, torch.zeros_like(zncc))
                count[d0:d0 + nd] += ok.float()
        score = torch.where(count > 0, score_sum / count.clamp_min(1), torch.full_like(score_sum, -1.0))
        textureless = var_r[0, 0] <= MIN_PATCH_STD**2
        score[:, textureless] = -1.0
        return score

    @staticmethod
    def _winner(
        score: torch.Tensor, inv_depths: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Winner-take-all over a score volume (D, h, w) (higher = better) of hypotheses ``inv_depths``
        (D, h, w), evenly spaced per pixel: refined inverse depth, softmax mass of the peak and its two
        neighbours, peak score, winning plane index (each (h, w))."""
        D = score.shape[0]
        best, k = score.max(0)
        km = (k - 1).clamp(0, D - 1)
        kp = (k + 1).clamp(0, D - 1)
        s0 = best
        sm = score.gather(0, km[None])[0]
        sp = score.gather(0, kp[None])[0]
        denom = sm - 2 * s0 + sp
        off = torch.where(denom < -1e-9, 0.5 * (sm - sp) / denom, torch.zeros_like(denom)).clamp(-0.5, 0.5)
        step = inv_depths[1] - inv_depths[0]
        inv = inv_depths.gather(0, k[None])[0] + off * step
        prob = torch.softmax(score / SOFTMAX_TEMPERATURE, dim=0)
        mass = prob.gather(0, k[None])[0] + torch.where(km != k, prob.gather(0, km[None])[0], 0.0) \
            + torch.where(kp != k, prob.gather(0, kp[None])[0], 0.0)
        return inv, mass, best, k

    def _match_frame(self, gray: torch.Tensor, i: int, nbrs: list[int], baselines: list[float], K: np.ndarray,
                     T_src_ref: list[np.ndarray], lo: float, hi: float
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[int]]:
        """Coarse-to-fine sweep of reference ``i`` against ``nbrs`` (baselines in pose units, ascending)
        over [``lo``, ``hi``]: depth (h, w) (0 = no valid match), matching confidence (h, w) in [0, 1]
        (before floor and consistency check), parallax (h, w) (``log_depth_parallax`` over all ``nbrs``) and
        the neighbours of the coarse level."""
        h, w = gray.shape[-2:]
        f = 0.5 * float(K[i, 0, 0] + K[i, 1, 1])
        srcs = [gray[j:j + 1] for j in nbrs]
        K_srcs = [K[j] for j in nbrs]

        def users(step: float, last: bool) -> list[int]:
            if last:
                return list(range(len(nbrs)))
            return [k for k, b in enumerate(baselines) if f * b * step <= COARSE_MAX_STEP_PX] or [0]

        def sweep(sel: list[int], hyp: torch.Tensor) -> torch.Tensor:
            return self._sweep(gray[i:i + 1], [srcs[k] for k in sel], K[i], [K_srcs[k] for k in sel],
                               [T_src_ref[k] for k in sel], hyp)

        D, R = self.num_depths, self.refine_depths
        step = (1.0 / lo - 1.0 / hi) / (D - 1)
        coarse_sel = users(step, self.refine_levels == 0)
        hyp = torch.linspace(1.0 / lo, 1.0 / hi, D, device=self.device)[:, None, None].expand(-1, h, w)
        inv, mass, best, k = self._winner(sweep(coarse_sel, hyp), hyp)
        valid = (best > MIN_PEAK_ZNCC) & (k > 0) & (k < D - 1)
        offsets = torch.arange(R, device=self.device, dtype=torch.float32) - 0.5 * (R - 1)
        for level in range(self.refine_levels):
            last = level == self.refine_levels - 1
            step = 3.0 * step / (R - 1)  # R planes over +-1.5 steps of the previous level
            hyp = (inv[None] + offsets[:, None, None] * step).clamp_min(1e-3 / hi)
            inv, _, best, k = self._winner(sweep(users(step, last), hyp), hyp)
            valid &= best > MIN_PEAK_ZNCC
            if last:
                valid &= (k > 0) & (k < R - 1)
        valid &= inv >= 0.5 / hi
        depth = torch.where(valid, 1.0 / inv.clamp_min(1e-12), 0.0)
        conf = torch.where(valid, best.clamp(0, 1) * mass, 0.0)
        parallax = log_depth_parallax(depth, K[i], K_srcs, T_src_ref)
        return depth, conf, parallax, [nbrs[k] for k in coarse_sel]

    def predict(
        self,
        images: np.ndarray,
        K: np.ndarray,
        T_world_cam: np.ndarray | None,
        *,
        depth: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
    ) -> DepthPrediction:
        """Depth (N, h, w) float32 in pose units and confidence (N, h, w) float32 in [0, 1] (0 = invalid).

        Diagnostics: ``neighbours`` and ``coarse_neighbours`` (per frame, batch indices),
        ``depth_range`` ([near, far] per frame, pose units, None without a neighbour), ``matched_fraction``
        (share of all pixels with a valid match), ``floor_removed_fraction`` / ``parallax_removed_fraction`` /
        ``consistency_removed_fraction`` (share of all pixels removed by the confidence floor / by the parallax
        limit / by the consistency check; per frame in ``floor_removed`` / ``parallax_removed`` /
        ``consistency_removed``), ``valid_fraction`` (share with a depth in the end)."""
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise InvalidInputError(f"images must be (N, h, w, 3), got shape {images.shape}")
        n, h, w = images.shape[:3]
        if np.shape(K) != (n, 3, 3):
            raise InvalidInputError(f"K must be ({n}, 3, 3), got shape {np.shape(K)}")
        if T_world_cam is None:
            raise InvalidInputError("depth source 'mvs' needs camera poses (T_world_cam), got None")
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (n, 4, 4):
            raise InvalidInputError(f"T_world_cam must be ({n}, 4, 4), got shape {T.shape}")
        if not np.isfinite(T).all():
            raise GeometryError("T_world_cam contains non-finite values")
        K = np.asarray(K, dtype=np.float64)
        t0 = time.perf_counter()
        gray = _to_gray(images, self.device)
        nbrs = select_neighbours(T, self.neighbours, self.max_view_angle_deg)
        T_cam_world = np.linalg.inv(T)
        out_d = np.zeros((n, h, w), np.float32)
        out_c = np.zeros((n, h, w), np.float32)
        out_p = np.zeros((n, h, w), np.float32)
        ranges: list[list[float] | None] = []
        coarse: list[list[int]] = []
        with torch.inference_mode():
            for i in range(n):
                if not nbrs[i]:
                    ranges.append(None)
                    coarse.append([])
                    continue
                baselines = [float(np.linalg.norm(T[j, :3, 3] - T[i, :3, 3])) for j in nbrs[i]]
                lo, hi = self.depth_range(K[i], w, baselines)
                ranges.append([lo, hi])
                d, c, par, cs = self._match_frame(gray, i, nbrs[i], baselines, K,
                                                  [T_cam_world[j] @ T[i] for j in nbrs[i]], lo, hi)
                coarse.append(cs)
                out_d[i] = d.cpu().numpy()
                out_c[i] = c.cpu().numpy()
                out_p[i] = par.cpu().numpy()
        matched = out_d > 0
        floored = matched & (out_c < self.confidence_floor)
        out_d[floored] = 0.0
        out_c[floored] = 0.0
        short = np.zeros_like(matched)
        if self.max_depth_sigma_rel > 0:
            sigma = np.where(out_p > 0, DISPARITY_PRECISION_PX / np.maximum(out_p, 1e-12), np.inf)
            short = (out_d > 0) & (sigma > self.max_depth_sigma_rel)
            out_d[short] = 0.0
            out_c[short] = 0.0
            out_c *= np.minimum(1.0, CONSISTENCY_REL_TOL / np.maximum(sigma, 1e-12)).astype(np.float32)
        inconsistent = np.zeros_like(matched)
        if self.consistency_views > 0:
            keep, agreement = consistency_filter(out_d, K, T, self.consistency_views)
            inconsistent = (out_d > 0) & ~keep
            out_c *= agreement
            out_d[inconsistent] = 0.0
            out_c[inconsistent] = 0.0
        pix = float(h * w)
        diag: dict[str, Any] = {
            "backend": self.name,
            "neighbours": nbrs,
            "coarse_neighbours": coarse,
            "depth_range": ranges,
            "num_depths": self.num_depths,
            "refine": [self.refine_levels, self.refine_depths],
            "confidence_floor": self.confidence_floor,
            "consistency_views": self.consistency_views,
            "matched_fraction": float(matched.mean()),
            "floor_removed_fraction": float(floored.mean()),
            "max_depth_sigma_rel": self.max_depth_sigma_rel,
            "parallax_removed_fraction": float(short.mean()),
            "parallax_removed": [float(x) / pix for x in short.sum(axis=(1, 2))],
            "consistency_removed_fraction": float(inconsistent.mean()),
            "floor_removed": [float(x) / pix for x in floored.sum(axis=(1, 2))],
            "consistency_removed": [float(x) / pix for x in inconsistent.sum(axis=(1, 2))],
            "valid_fraction": float((out_d > 0).mean()),
            "seconds": time.perf_counter() - t0,
        }
        if any(not nb for nb in nbrs):
            diag["warning"] = "frames without a neighbour at a non-zero baseline got no depth"
        return DepthPrediction(depth=out_d, confidence=out_c, K=K.copy(), sky=None, diagnostics=diag)
