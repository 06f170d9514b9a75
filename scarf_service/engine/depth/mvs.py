"""The ``mvs`` depth backend: classical plane-sweep multi-view stereo on the known poses (torch).

For each reference frame of the batch, ``neighbours`` source frames (largest baseline among the
frames that look the same way, see ``select_neighbours``) are warped onto ``num_depths``
fronto-parallel planes of the reference camera, sampled uniformly in inverse depth. The photometric
cost is ZNCC over a ``window`` x ``window`` patch (box filters by running sums), averaged over the
neighbours that see the point. Winner-take-all over the planes with
a parabola fit on the three scores around the peak gives sub-plane inverse depth.

Confidence in [0, 1]: ``max(peak ZNCC, 0) * sharpness``, where sharpness is the softmax mass
(temperature ``SOFTMAX_TEMPERATURE``) of the peak and its two neighbouring planes; 0 where invalid
(no neighbour sees the pixel, textureless patch, peak ZNCC <= 0, peak at the first or last
plane).

Depth range when not given, from the poses (per reference frame, ``b`` = median baseline to its
neighbours, ``f`` = mean focal length in pixels, ``w`` = image width):
``min_depth = f b / (MAX_DISPARITY_FRACTION w)`` (the largest plausible disparity is a fraction of
the image), ``max_depth = min(f b / MIN_DISPARITY_PX, MAX_DEPTH_BASELINES b)`` (below half a pixel of
disparity the depth is unobservable; beyond ~100 baselines it is too uncertain to be useful).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F  # noqa: N812

from scarf_service.engine.depth.base import DepthPrediction
from scarf_service.errors import ConfigError, GeometryError, InvalidInputError

MAX_DISPARITY_FRACTION = 0.5
MIN_DISPARITY_PX = 0.5
MAX_DEPTH_BASELINES = 100.0
#: Neighbours closer than this (pose units) to the reference camera carry no parallax.
MIN_BASELINE = 1e-3
#: Patches whose intensity standard deviation is below this (intensity in [0, 1]) are textureless.
MIN_PATCH_STD = 2.0 / 255.0
SOFTMAX_TEMPERATURE = 0.05
#: A pixel whose best mean ZNCC is not above this has no reliable match (invalid).
MIN_PEAK_ZNCC = 0.0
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
    """For each frame of (N, 4, 4) poses, up to ``count`` source frames: those whose optical axis is
    within ``max_angle_deg`` of the reference's, largest baseline first (most parallax while the views
    still overlap); then, if too few, the remaining frames by smallest axis angle. Frames within
    ``MIN_BASELINE`` of the reference (no parallax) are never used."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    C = T[:, :3, 3]
    z = T[:, :3, 2]
    base = np.linalg.norm(C[:, None] - C[None], axis=-1)  # (N, N)
    angle = np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0)))
    out = []
    for i in range(len(T)):
        cand = [j for j in range(len(T)) if j != i and base[i, j] > MIN_BASELINE]
        close = sorted((j for j in cand if angle[i, j] <= max_angle_deg), key=lambda j: -base[i, j])
        rest = sorted((j for j in cand if angle[i, j] > max_angle_deg), key=lambda j: angle[i, j])
        out.append((close + rest)[:count])
    return out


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
    """Plane-sweep MVS over the batch's known poses.

    ``num_depths`` planes (inverse-depth sampling) between ``min_depth`` and ``max_depth`` (metres;
    None = from the poses, see the module docstring), ``neighbours`` source frames per reference,
    ZNCC ``window`` (odd, pixels), ``device`` cpu|cuda|auto, ``max_view_angle_deg`` the largest optical
    axis angle of a preferred source frame.
    """

    name = "mvs"

    def __init__(
        self,
        num_depths: int = 64,
        min_depth: float | None = None,
        max_depth: float | None = None,
        neighbours: int = 2,
        window: int = 9,
        device: str = "cpu",
        max_view_angle_deg: float = 25.0,
    ) -> None:
        if num_depths < 3:
            raise ConfigError(f"num_depths must be >= 3, got {num_depths}")
        if window < 1 or window % 2 == 0:
            raise ConfigError(f"window must be a positive odd number of pixels, got {window}")
        if neighbours < 1:
            raise ConfigError(f"neighbours must be >= 1, got {neighbours}")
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
        self.device = torch.device(device)

    def depth_range(self, K: np.ndarray, width: int, baseline: float) -> tuple[float, float]:
        """(min, max) depth in pose units for a reference with intrinsics ``K`` (3, 3), image ``width``
        and median neighbour ``baseline``; explicit ``min_depth``/``max_depth`` win."""
        f = 0.5 * float(K[0, 0] + K[1, 1])
        lo = f * baseline / (MAX_DISPARITY_FRACTION * width)
        hi = min(f * baseline / MIN_DISPARITY_PX, MAX_DEPTH_BASELINES * baseline)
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
        (D, h, w), evenly spaced per pixel: refined inverse depth, confidence, peak score, validity
        (each (h, w))."""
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
        conf = best.clamp_min(0) * mass
        valid = (best > MIN_PEAK_ZNCC) & (k > 0) & (k < D - 1) & (inv > 0)
        return inv, conf, best, valid

    def predict(
        self,
        images: np.ndarray,
        K: np.ndarray,
        T_world_cam: np.ndarray | None,
        *,
        depth: np.ndarray | None = None,
        confidence: np.ndarray | None = None,
    ) -> DepthPrediction:
        """Depth (N, h, w) float32 in pose units and confidence (N, h, w) float32 in [0, 1]."""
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
        ranges: list[list[float] | None] = []
        with torch.inference_mode():
            for i in range(n):
                if not nbrs[i]:
                    ranges.append(None)
                    continue
                baselines = [float(np.linalg.norm(T[j, :3, 3] - T[i, :3, 3])) for j in nbrs[i]]
                lo, hi = self.depth_range(K[i], w, float(np.median(baselines)))
                ranges.append([lo, hi])
                inv_planes = torch.linspace(1.0 / lo, 1.0 / hi, self.num_depths, device=self.device)
                args = (gray[i:i + 1], [gray[j:j + 1] for j in nbrs[i]], K[i], [K[j] for j in nbrs[i]],
                        [T_cam_world[j] @ T[i] for j in nbrs[i]])
                coarse = inv_planes[:, None, None].expand(-1, h, w)
                inv, conf, _, valid = self._winner(self._sweep(*args, coarse), coarse)
                d = torch.where(valid, 1.0 / inv.clamp_min(1e-12), 0.0)
                out_d[i] = d.cpu().numpy()
                out_c[i] = torch.where(valid, conf, 0.0).cpu().numpy()
        diag: dict[str, Any] = {
            "backend": self.name,
            "neighbours": nbrs,
            "depth_range": ranges,
            "num_depths": self.num_depths,
            "valid_fraction": float((out_d > 0).mean()),
            "seconds": time.perf_counter() - t0,
        }
        if any(not nb for nb in nbrs):
            diag["warning"] = "frames without a neighbour at a non-zero baseline got no depth"
        return DepthPrediction(depth=out_d, confidence=out_c, K=K.copy(), sky=None, diagnostics=diag)
