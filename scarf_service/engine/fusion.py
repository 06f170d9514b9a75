"""Point fusion inside a submap (method step 6).

Frames are processed in order. The valid pixels of frame ``i`` are projected into the previous
frame(s) ``j``; a pixel corresponds to the point of frame ``j``'s nearest pixel when the projected
z-depth is within ``threshold`` (m) of frame ``j``'s depth there. Each target pixel takes at most
one source (the closest in depth; ties go to the lower source pixel index), so every fused point
holds at most one pixel per frame. A fused point's position and colour are the confidence-weighted
means of its pixels' world points and colours, and its confidence is the sum of theirs. Pixels
without a correspondence start new points. Because a target pixel may itself be fused into an
earlier frame's point, chains merge transitively (frame 2 -> 1 -> 0 gives one point).

``neighbours`` > 1: pixels that found no partner in frame ``i-1`` try ``i-2``, then ``i-3``, ...
(a point already fed by frame ``i`` is not offered again). Measured with
``bench.fusion_bench.neighbours_study`` (analytic room, 6 orbit frames at 504x378 12 deg apart,
Gaussian z-noise sigma, threshold 5 cm; point reduction / mean distance to the true surface):

=========  ==============  ===============  ===============  ===============
sigma      unfused error   k = 1            k = 2            k = 3
=========  ==============  ===============  ===============  ===============
0.5 cm     3.30 mm         70.2 % / 2.21    70.6 % / 2.19    70.8 % / 2.18
1 cm       6.59 mm         67.9 % / 4.70    68.9 % / 4.61    69.4 % / 4.56
2 cm       13.16 mm        60.2 % / 12.05   63.7 % / 11.67   65.0 % / 11.50
=========  ==============  ===============  ===============  ===============

So more neighbours help, but little: they catch pixels whose partner in ``i-1`` was invalid,
occluded or too noisy (more of those at higher noise), for about 5 % (k = 2) to 10-20 % (k = 3)
more CPU time. The default (``MapConfig.fusion_neighbours``) stays 1, as in the paper; k = 2 is a
cheap option for noisy depth.

Depth is z-depth in metres (already scaled), poses camera-to-world ``T_world_cam``, OpenCV axes.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from scarf_service.errors import GeometryError, InvalidInputError
from scarf_service.geometry.projection import backproject_depth
from scarf_service.geometry.se3 import invert_pose, validate_pose

MIN_PROJECTED_Z = 1e-6
"""Projected points closer than this (m) to the target camera plane are not matched."""
CONFIDENCE_FLOOR = 1e-6
"""Fusion weights below this (confidence 0 on a valid pixel) are raised to it, so every point has a mean."""
_DIFF_QUANTUM = 1e-6
"""Depth-difference resolution (m) of the "closest in depth" tie rule."""
_NO_KEY = np.iinfo(np.int64).max
_MAX_Q = float(np.iinfo(np.int32).max)
_MAX_PIXELS = 2**24
"""Flat pixel indices are formed in float32, exact below 2**24."""


@dataclass
class FusedPoints:
    """The points of one submap after fusion.

    points: (P, 3) float32 world frame, metres. colors: (P, 3) uint8 RGB. confidence: (P,) float32,
    summed over fused pixels. pixel_index: (N, h, w) int32, for each valid pixel the point it produced
    or was fused into, -1 elsewhere. n_input: number of valid input pixels. fused_fraction:
    ``1 - P / n_input`` (0 when nothing was fused or there is no input).
    """

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray
    pixel_index: np.ndarray
    n_input: int
    fused_fraction: float

    @property
    def n_points(self) -> int:
        return len(self.points)


def _check_inputs(depth: np.ndarray, valid: np.ndarray, confidence: np.ndarray, colors: np.ndarray,
                  K: np.ndarray, T_world_cam: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate shapes and values; return float32 depth/confidence, bool valid, uint8 colours,
    float64 K and poses. Raises ``InvalidInputError`` / ``GeometryError`` naming the bad argument."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 3:
        raise InvalidInputError(f"depth must be (N, h, w), got shape {depth.shape}")
    N, h, w = depth.shape
    valid = np.asarray(valid)
    if valid.shape != depth.shape or valid.dtype != np.bool_:
        raise InvalidInputError(
            f"valid must be a bool array of shape {depth.shape}, got {valid.dtype} {valid.shape}"
        )
    confidence = np.asarray(confidence, dtype=np.float32)
    if confidence.shape != depth.shape:
        raise InvalidInputError(f"confidence must have shape {depth.shape}, got {confidence.shape}")
    colors = np.asarray(colors)
    if colors.shape != (N, h, w, 3):
        raise InvalidInputError(f"colors must have shape {(N, h, w, 3)}, got {colors.shape}")
    if colors.dtype != np.uint8:
        raise InvalidInputError(f"colors must be uint8, got {colors.dtype}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (N, 3, 3):
        raise GeometryError(f"K must have shape {(N, 3, 3)}, got {K.shape}")
    if not np.all(np.isfinite(K)) or np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
        raise GeometryError("K must be finite with positive focal lengths")
    T = validate_pose(T_world_cam)
    if T.shape != (N, 4, 4):
        raise GeometryError(f"T_world_cam must have shape {(N, 4, 4)}, got {T.shape}")
    return depth, valid, confidence, colors, K, T


def _check_values(z: np.ndarray, c: np.ndarray, frame: int) -> None:
    """Depth ``z`` (n,) of one frame's valid pixels must be finite and > 0, confidence ``c`` (n,)
    finite and >= 0."""
    if z.size and not (z.min() > 0 and np.isfinite(z.max())):
        raise InvalidInputError(f"depth of frame {frame} must be finite and > 0 wherever valid is True")
    if c.size and not (c.min() >= 0 and np.isfinite(c.max())):
        raise InvalidInputError(f"confidence of frame {frame} must be finite and >= 0 wherever valid is True")


def backproject_frames(depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray
                       ) -> np.ndarray:
    """World points (N, h, w, 3) float32 of z-depth maps (N, h, w) (m) with intrinsics (N, 3, 3) and
    poses ``T_world_cam`` (N, 4, 4). Pixels where ``valid`` (N, h, w) is False are NaN."""
    depth = np.asarray(depth, np.float32)
    T = np.asarray(T_world_cam, np.float64)
    pc = backproject_depth(depth, K)
    R = T[:, :3, :3].astype(np.float32)
    t = T[:, :3, 3].astype(np.float32)
    pw = np.einsum("nij,nhwj->nhwi", R, pc) + t[:, None, None, :]
    pw[~np.asarray(valid, bool)] = np.nan
    return pw


class _Workspace:
    """Scratch arrays of one image size (``hw`` pixels), reused by every frame pair of a fusion and by the next
    fusion in the same thread.

    Why: fusion makes ~30 temporaries of an image's size per frame. Fresh each time, every one of them is new
    memory for the kernel to map and zero; with the allocator every ``scarf`` command sets (glibc's mmap
    threshold fixed at 128 KiB, ``scarf_service.process``) each is its own mapping, given back when freed, so
    a 6-frame 504x378 submap took ~47 000 page faults per fusion (measured: 256 ms CPU, 140 ms of it in the
    kernel, against 93 ms with glibc's default). Reused, they are mapped once per thread (~19 MB at 504x378).
    """

    def __init__(self, hw: int) -> None:
        self.hw = hw
        f4 = [np.empty(hw, np.float32) for _ in range(10)]
        self.grid, self.f_a, self.f_b, self.z, self.c = f4[:5]
        self.rows = (f4[5], f4[6], f4[7])  # the three rows of a projection, then of the world points
        self.zp, self.cp = f4[8], f4[9]
        self.tgt, self.q, self.k2, self.best, self.ids, self.perm = (np.empty(hw, np.int64) for _ in range(6))
        self.slots = np.arange(hw, dtype=np.int64)
        self.tp = np.empty(hw, np.int32)
        self.inside, self.ok, self.tmp = (np.empty(hw, bool) for _ in range(3))
        self.col = np.empty((hw, 3), np.uint8)


_local = threading.local()


def _workspace(hw: int) -> _Workspace:
    """This thread's workspace for images of ``hw`` pixels (made anew only for another size)."""
    ws: _Workspace | None = getattr(_local, "ws", None)
    if ws is None or ws.hw != hw:
        ws = _Workspace(hw)
        _local.ws = ws
    return ws


def _pixel_transform(M: np.ndarray, K: np.ndarray, z: np.ndarray, idx: np.ndarray | None, h: int, w: int,
                     ws: _Workspace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows of ``M @ [p; 1]`` for the camera points ``p = z * K^-1 [u, v, 1]`` of the flat pixel
    indices ``idx`` (n,) (None: all h * w pixels in order) with z-depths ``z`` (n,) float32; M: (3, 4).
    Returns three (n,) float32 views of ``ws.rows`` (overwritten by the next call).

    Uses separability: ``M[r, :3] @ K^-1 [u, v, 1]`` is a column term plus a row term, so one
    broadcast add over the image and one gather per row replace the per-point matrix product
    (no gather at all when every pixel is valid).
    """
    n = len(z)
    ru = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    rv = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    g = ws.grid[: h * w]
    out = []
    for r in range(3):
        np.add((M[r, 0] * ru).astype(np.float32)[None, :], (M[r, 1] * rv + M[r, 2]).astype(np.float32)[:, None],
               out=g.reshape(h, w))
        val = ws.rows[r][:n]
        if idx is None:
            np.multiply(g, z, out=val)
        else:
            np.take(g, idx, out=val, mode="clip")
            val *= z
        val += np.float32(M[r, 3])
        out.append(val)
    return out[0], out[1], out[2]


def _match(proj: tuple[np.ndarray, np.ndarray, np.ndarray], depth_j: np.ndarray, index_j: np.ndarray,
           h: int, w: int, threshold: float, ws: _Workspace, taken: np.ndarray | None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences in frame j of source points already multiplied by ``K_j [R | t]_{j<-i}``.

    proj: (a, b, z_j), each (n,) float32, pixel = (a / z_j, b / z_j); all three are overwritten.
    depth_j / index_j: (h * w,) frame j's depth and point index (-1 where invalid). taken: (P_total,)
    bool, points frame i already feeds (or None). ws: scratch arrays (``_Workspace``). Returns (source slots
    into ``proj``, target point ids), one source per target pixel (the smallest depth difference, then
    the lowest slot).
    """
    a, b, qz = proj
    n = len(qz)
    inside, tmp, ok = ws.inside[:n], ws.tmp[:n], ws.ok[:n]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        iz = np.divide(np.float32(1.0), qz, out=ws.f_a[:n])
        u = np.multiply(a, iz, out=a)
        v = np.multiply(b, iz, out=b)
        np.greater_equal(u, -0.5, out=inside)
        inside &= np.less(u, w - 0.5, out=tmp)
        inside &= np.greater_equal(v, -0.5, out=tmp)
        inside &= np.less(v, h - 0.5, out=tmp)
        inside &= np.greater(qz, MIN_PROJECTED_Z, out=tmp)
        # flat target pixel rint(v) * w + rint(u) in float32 (exact: h * w < _MAX_PIXELS); 0 outside
        np.rint(u, out=u)
        np.rint(v, out=v)
        v *= np.float32(w)
        v += u
        np.copyto(v, np.float32(0.0), where=np.logical_not(inside, out=tmp))
        tgt = ws.tgt[:n]
        np.copyto(tgt, v, casting="unsafe")
    tp = np.take(index_j, tgt, out=ws.tp[:n], mode="clip")
    diff = np.subtract(qz, np.take(depth_j, tgt, out=ws.f_b[:n], mode="clip"), out=qz)
    np.abs(diff, out=diff)
    np.less_equal(diff, threshold, out=ok)
    ok &= inside
    ok &= np.greater_equal(tp, 0, out=tmp)
    if taken is not None:
        ok &= ~taken[np.maximum(tp, 0)]
    # key = (quantized depth difference << 32) | source slot; rejected candidates never win
    qf = np.multiply(diff, np.float32(1.0 / _DIFF_QUANTUM), out=iz)
    np.minimum(qf, _MAX_Q, out=qf)
    q = ws.q[:n]
    np.copyto(q, qf, casting="unsafe")
    q <<= 32
    q |= ws.slots[:n]
    np.copyto(q, _NO_KEY, where=np.logical_not(ok, out=tmp))
    best = ws.best
    best.fill(_NO_KEY)
    np.minimum.at(best, tgt, q)
    win = np.equal(np.take(best, tgt, out=ws.k2[:n], mode="clip"), q, out=tmp)
    win &= ok
    src = np.flatnonzero(win)
    return src, np.take(tp, src)


def fuse_frames(depth: np.ndarray, valid: np.ndarray, confidence: np.ndarray, colors: np.ndarray,
                K: np.ndarray, T_world_cam: np.ndarray, *, threshold: float = 0.05, neighbours: int = 1,
                enabled: bool = True) -> FusedPoints:
    """Fuse the valid pixels of a submap's frames into points (see the module docstring).

    depth: (N, h, w) float32 scaled z-depth (m), finite and > 0 where valid. valid: (N, h, w) bool.
    confidence: (N, h, w) float32, finite and >= 0 where valid (weights floored at ``CONFIDENCE_FLOOR``).
    colors: (N, h, w, 3) uint8 RGB. K: (N, 3, 3) intrinsics of the depth maps.
    T_world_cam: (N, 4, 4) camera-to-world poses. threshold: depth-agreement threshold (m).
    neighbours: previous frames each frame is fused into (1 = the paper's i -> i-1).
    enabled: False gives :func:`stack_frames` (one point per valid pixel, nothing merged).

    Cost (6 frames at 504x378, one core; ``bench.fusion_bench``): per frame pair one separable projection
    and one scatter-min of packed (depth difference, slot) keys over all candidates; then each frame adds its
    pixels' weighted values straight into their points. A point holds at most one pixel per frame, so those
    adds have distinct targets and run in frame order: bit-identical to one scatter-add over all pixels. Every
    temporary of an image's size lives in a per-thread ``_Workspace`` (no fresh memory per frame).
    """
    if not enabled:
        return stack_frames(depth, valid, confidence, colors, K, T_world_cam)
    threshold = float(threshold)
    if not np.isfinite(threshold) or threshold <= 0:
        raise InvalidInputError(f"threshold must be a positive distance in metres, got {threshold}")
    if isinstance(neighbours, bool) or int(neighbours) != neighbours or neighbours < 1:
        raise InvalidInputError(f"neighbours must be an integer >= 1, got {neighbours!r}")
    depth, valid, confidence, colors, K, T = _check_inputs(depth, valid, confidence, colors, K, T_world_cam)
    N, h, w = depth.shape
    hw = h * w
    if hw >= _MAX_PIXELS:
        raise InvalidInputError(f"fusion supports images below {_MAX_PIXELS} pixels, got {h}x{w}")
    ws = _workspace(hw)
    d_flat = depth.reshape(N, hw)
    c_flat = confidence.reshape(N, hw)
    col_flat = colors.reshape(N, hw, 3)
    counts = np.count_nonzero(valid.reshape(N, hw), axis=1)
    n_input = int(counts.sum())

    pixel_index = np.full((N, hw), -1, dtype=np.int32)
    # per point: sums of conf * (x, y, z, r, g, b) and conf. A point gets at most one pixel per
    # frame, so each frame adds into distinct points (in frame order, as float32) instead of one
    # scatter-add over all pixels.
    sums = np.empty((7, n_input), np.float32)
    T_cam_world = invert_pose(T)
    # positions are summed relative to the mean camera centre: float32 keeps sub-mm precision far
    # from the world origin
    origin = T[:, :3, 3].mean(axis=0)
    T_local = T.copy()
    T_local[:, :3, 3] -= origin
    n_points = 0
    for i in range(N):
        n = int(counts[i])
        if n == 0:
            continue
        dense = n == hw  # every pixel valid: the pixel indices are 0..hw-1
        idx = None if dense else np.flatnonzero(valid[i].reshape(-1))
        z = d_flat[i] if idx is None else np.take(d_flat[i], idx, out=ws.z[:n], mode="clip")
        ci = np.take(c_flat[i], idx, out=ws.c[:n], mode="clip") if idx is not None else c_flat[i]
        _check_values(z, ci, i)
        ci = np.maximum(ci, np.float32(CONFIDENCE_FLOOR), out=ws.c[:n])
        free = np.ones(n, bool)  # pixels without a partner yet
        taken: np.ndarray | None = None  # points of earlier frames already fed by frame i
        srcs, tps = [], []
        for j in range(i - 1, max(-1, i - 1 - int(neighbours)), -1):
            rem = None if j == i - 1 else np.flatnonzero(free)
            if rem is not None and len(rem) == 0:
                break
            proj = _pixel_transform(K[j] @ (T_cam_world[j] @ T[i])[:3], K[i], z if rem is None else z[rem],
                                    idx if rem is None else (rem if idx is None else idx[rem]), h, w, ws)
            src, tp = _match(proj, d_flat[j], pixel_index[j], h, w, threshold, ws, taken)
            if rem is not None:
                src = rem[src]
            free[src] = False
            srcs.append(src)
            tps.append(tp)
            if neighbours > 1:
                if taken is None:
                    taken = np.zeros(n_input, bool)
                taken[tp] = True
        # this frame's pixels reordered: new points first (ids n_points, ...), then the fused ones
        ids = ws.ids[:n]
        if srcs:
            src = np.concatenate(srcs) if len(srcs) > 1 else srcs[0]
            tp = np.concatenate(tps) if len(tps) > 1 else tps[0]
            new = np.flatnonzero(free)
            n_new = len(new)
            perm = ws.perm[:n]
            perm[:n_new] = new
            perm[n_new:] = src
            np.add(ws.slots[:n_new], n_points, out=ids[:n_new])
            ids[n_new:] = tp
            pix = perm if idx is None else np.take(idx, perm, out=ws.k2[:n], mode="clip")
            zp, cp = np.take(z, perm, out=ws.zp[:n], mode="clip"), np.take(ci, perm, out=ws.cp[:n], mode="clip")
        else:
            n_new = n
            np.add(ws.slots[:n], n_points, out=ids)
            pix, zp, cp = (ws.slots[:n] if idx is None else idx), z, ci
        pixel_index[i][pix] = ids
        X, Y, Z = _pixel_transform(T_local[i][:3], K[i], zp, None if n_new == hw else pix, h, w, ws)
        col = np.take(col_flat[i], pix, axis=0, out=ws.col[:n], mode="clip")
        tp = ids[n_new:]
        c_new, c_fused = cp[:n_new], cp[n_new:]
        prod = ws.f_a[: n - n_new]
        for k, val in enumerate((X, Y, Z, col[:, 0], col[:, 1], col[:, 2])):
            np.multiply(val[:n_new], c_new, out=sums[k, n_points:n_points + n_new])
            if len(tp):  # distinct tp: the same as sums[k, tp] += ..., in frame order
                np.add.at(sums[k], tp, np.multiply(val[n_new:], c_fused, out=prod))
        sums[6, n_points:n_points + n_new] = c_new
        if len(tp):
            np.add.at(sums[6], tp, c_fused)
        n_points += n_new
    sums = sums[:, :n_points]
    conf_out = sums[6].copy()
    inv = np.divide(np.float32(1.0), conf_out, out=sums[6])
    points = np.empty((n_points, 3), np.float32)
    colors_out = np.empty((n_points, 3), np.uint8)
    for k in range(3):
        np.multiply(sums[k], inv, out=points[:, k])
        points[:, k] += np.float32(origin[k])
        mean = np.multiply(sums[3 + k], inv, out=sums[3 + k])
        colors_out[:, k] = np.rint(mean, out=mean)  # a weighted mean of values in [0, 255]
    frac = 1.0 - n_points / n_input if n_input else 0.0
    return FusedPoints(points, colors_out, conf_out, pixel_index.reshape(N, h, w), n_input, float(frac))


def stack_frames(depth: np.ndarray, valid: np.ndarray, confidence: np.ndarray, colors: np.ndarray,
                 K: np.ndarray, T_world_cam: np.ndarray) -> FusedPoints:
    """The unfused counterpart of :func:`fuse_frames`: one point per valid pixel, in frame then
    row-major pixel order (same arguments and output type)."""
    depth, valid, confidence, colors, K, T = _check_inputs(depth, valid, confidence, colors, K, T_world_cam)
    N, h, w = depth.shape
    d_flat = depth.reshape(N, h * w)
    c_flat = confidence.reshape(N, h * w)
    parts = []
    for i in range(N):
        idx = np.flatnonzero(valid[i].reshape(-1))
        z = np.take(d_flat[i], idx)
        _check_values(z, np.take(c_flat[i], idx), i)
        X, Y, Z = _pixel_transform(T[i][:3], K[i], z, idx, h, w, _workspace(h * w))
        parts.append(np.stack([X, Y, Z], axis=1))
    points = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
    n_input = len(points)
    pixel_index = np.full((N, h, w), -1, np.int32)
    pixel_index[valid] = np.arange(n_input, dtype=np.int32)
    return FusedPoints(points.astype(np.float32, copy=False), colors[valid],
                       confidence[valid].astype(np.float32), pixel_index, int(n_input), 0.0)
