"""Held-out depth-error models (issue 12): what a GFM's depth of one batch may look like, independent of
``sim.gfm``. Every model is a function ``(depth_gt (N, H, W) float metres (0 = no surface), rng) ->
(depth (N, H, W) float32 metres (0 = invalid), confidence (N, H, W) float32 (higher = better, 0 where
depth is 0), truth)`` with ``truth`` a dict of what was injected; ``truth["scale"]`` (N,) is the per-frame
scale factor s_i (the depth is about s_i · D_i: a perfect mapper multiplies frame i by 1 / s_i).

Notation: D the exact z-depth, x̂ = (u - (W-1)/2) / (W/2), ŷ = (v - (H-1)/2) / (H/2) image coordinates
in about [-1, 1], n ~ N(0, 1) per pixel, edges E = the background pixel of every depth discontinuity
(``depth_edges``: a step of inverse depth off both neighbouring steps by more than 5 %, or no surface next
door; 0.3–1 % of the pixels in the held-out worlds).

- ``gfm_tilt``: s = exp(N(0, 0.03²)); a, b ~ N(0, 0.02²) per frame;
  d = s · D̃ · (1 + a·x̂ + b·ŷ) · (1 + 0.005·n), where D̃ = D off edges and on edges a flying pixel
  D̃ = λ·min₃ₓ₃(D) + (1 - λ)·max₃ₓ₃(D), λ ~ U(0, 1). Confidence U(0.9, 1.0) off edges, U(0.05, 0.4) on
  flying pixels.
- ``uninformative``: s = exp(N(0, 0.05²)); d = s · D · (1 + 0.01·n) · g, with g = exp(±U(0.15, 0.7)) on a
  random 2–3 % of pixels (gross outliers, scattered) and 1 elsewhere. Confidence carries no information:
  U(0, 1) independent of everything, or (with probability 0.3 per batch) the constant 1.
- ``affine_warp``: s = exp(N(0, 0.04²)), shift β ~ N(0, (0.02·median(D))²) per frame (median over the
  batch: 3–4 cm in a room, 7 mm at a table top, 30 cm in the street), w a smooth field (6 random
  cosines of at most 1.5 cycles per image) of RMS U(1 %, 2 %) per frame;
  d = s · D · (1 + w) · (1 + 0.003·n) + β, and holes: random smooth blobs covering U(5 %, 15 %) of every
  frame get d = 0. Confidence partly informative: c = 0.5·U(0, 1) + 0.5·exp(-|e| / 0.02) with the pixel's
  relative error e = d / (s·D) - 1.
- ``heavy_tail``: s = exp(N(0, 0.04²)); d = s · D · clip(1 + 0.006·t₂.₅, 0.3, 3) (Student-t, ν = 2.5).
  Confidence informative: c = clip(exp(N(0, 0.3²)) / (1 + (|e| / 0.01)²), 0.001, 1) with e the pixel's
  relative error (monotone in |e|, with noise).

Batch semantics (``corrupt_batches``): a model is applied to each batch of ``batch_size`` frames (starts
0, B-1, 2(B-1), ...); a frame in two batches keeps the depth of the first batch that contains it.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from scipy import ndimage

Truth = dict[str, np.ndarray | float | str]
ErrorModel = Callable[[np.ndarray, "np.random.Generator | int"], tuple[np.ndarray, np.ndarray, Truth]]
EDGE_REL = 0.05


def _rng(r: np.random.Generator | int) -> np.random.Generator:
    return r if isinstance(r, np.random.Generator) else np.random.default_rng(int(r))


def _coords(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """x̂, ŷ (H, W) in about [-1, 1] (image centre 0)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return (u - (w - 1) / 2) / (w / 2), (v - (h - 1) / 2) / (h / 2)


def depth_edges(D: np.ndarray, rel: float = EDGE_REL) -> np.ndarray:
    """Depth-discontinuity pixels (N, H, W) bool of depth (N, H, W) metres: the background side (one pixel)
    of every jump. Inverse depth q = 1/D is linear in the image on a plane, so a step of q between two
    neighbours that differs from both adjacent steps by more than ``rel`` · q is a
    discontinuity (slanted planes and creases are not); a pixel next to one without surface (0) is an
    edge too."""
    D = np.asarray(D, np.float64)
    with np.errstate(divide="ignore"):
        q = np.where(D > 0, 1.0 / np.where(D > 0, D, 1.0), 0.0)
    e = np.zeros(D.shape, bool)
    for axis in (1, 2):
        qm = np.moveaxis(q, axis, -1)
        g = np.diff(qm, axis=-1)  # (..., L-1): step between k and k+1
        gp = np.concatenate([g[..., :1], g[..., :-1]], -1)
        gn = np.concatenate([g[..., 1:], g[..., -1:]], -1)
        jump = np.minimum(np.abs(g - gp), np.abs(g - gn)) > rel * np.maximum(qm[..., :-1], qm[..., 1:])
        jump |= (qm[..., :-1] > 0) != (qm[..., 1:] > 0)
        em = np.moveaxis(e, axis, -1)
        em[..., :-1] |= jump & (g > 0)  # the farther pixel of the pair (smaller q) is the edge pixel
        em[..., 1:] |= jump & (g <= 0)
    return e & (D > 0)


def smooth_field(n: int, h: int, w: int, rng: np.random.Generator, rms: np.ndarray,
                 max_cycles: float = 1.5, terms: int = 6) -> np.ndarray:
    """Smooth random fields (n, h, w): per frame a sum of ``terms`` cosines with random directions,
    phases and frequencies ≤ ``max_cycles`` per image, scaled to RMS ``rms`` (n,)."""
    x, y = _coords(h, w)
    f = rng.uniform(0.2, max_cycles, (n, terms)) * np.pi  # x̂ spans 2: cycles per image = f / π
    th = rng.uniform(0, 2 * np.pi, (n, terms))
    ph = rng.uniform(0, 2 * np.pi, (n, terms))
    amp = rng.uniform(0.5, 1.0, (n, terms))
    arg = (f * np.cos(th))[..., None, None] * x + (f * np.sin(th))[..., None, None] * y + ph[..., None, None]
    F = np.sum(amp[..., None, None] * np.cos(arg), axis=1)
    F -= F.mean(axis=(1, 2), keepdims=True)
    F *= (np.asarray(rms, np.float64) / np.sqrt(np.mean(F * F, axis=(1, 2))))[:, None, None]
    return F


def blob_mask(n: int, h: int, w: int, rng: np.random.Generator, share: np.ndarray, cells: int = 8) -> np.ndarray:
    """Random smooth blobs (n, h, w) bool covering ``share`` (n,) of each frame: low-resolution noise
    (``cells`` across), upsampled bicubically, thresholded at its (1 - share) quantile."""
    ch = max(2, round(cells * h / w))
    out = np.zeros((n, h, w), bool)
    for i in range(n):  # one resize per frame (not per pixel)
        z = cv2.resize(rng.uniform(0, 1, (ch, cells)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        out[i] = z > np.quantile(z, 1.0 - float(share[i]))
    return out


def _finish(d: np.ndarray, c: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ok = (D > 0) & np.isfinite(d) & (d > 0)
    return np.where(ok, d, 0.0).astype(np.float32), np.where(ok, c, 0.0).astype(np.float32)


def gfm_tilt(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, Truth]:
    """Per-frame scale (σ 3 %), a planar tilt (±2 % at the border), 0.5 % noise, flying pixels at depth
    edges with low confidence; confidence U(0.9, 1) elsewhere. See the module docstring."""
    g = _rng(rng)
    D = np.asarray(depth_gt, np.float64)
    n, h, w = D.shape
    s = np.exp(g.normal(0.0, 0.03, n))
    ab = g.normal(0.0, 0.02, (n, 2))
    x, y = _coords(h, w)
    edges = depth_edges(D)
    fg = ndimage.minimum_filter(np.where(D > 0, D, np.inf), size=(1, 3, 3), mode="nearest")
    bg = ndimage.maximum_filter(D, size=(1, 3, 3), mode="nearest")
    lam = g.uniform(0.0, 1.0, D.shape)
    Dt = np.where(edges, lam * fg + (1 - lam) * bg, D)
    tilt = 1.0 + ab[:, 0, None, None] * x + ab[:, 1, None, None] * y
    d = s[:, None, None] * Dt * tilt * (1.0 + 0.005 * g.normal(0.0, 1.0, D.shape))
    c = np.where(edges, g.uniform(0.05, 0.4, D.shape), g.uniform(0.9, 1.0, D.shape))
    d, c = _finish(d, c, D)
    return d, c, {"scale": s, "tilt": ab, "flying_share": float(edges.mean()), "noise": 0.005}


def uninformative(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, Truth]:
    """Per-frame scale (σ 5 %), 1 % noise, 2–3 % scattered gross outliers, a confidence that carries no
    information (uniform random, or constant 1 for 30 % of batches). See the module docstring."""
    g = _rng(rng)
    D = np.asarray(depth_gt, np.float64)
    n = D.shape[0]
    s = np.exp(g.normal(0.0, 0.05, n))
    share = np.asarray(g.uniform(0.02, 0.03, n))
    out = g.uniform(0.0, 1.0, D.shape) < share[:, None, None]
    gross = np.exp(g.choice([-1.0, 1.0], D.shape) * g.uniform(0.15, 0.7, D.shape))
    d = s[:, None, None] * D * (1.0 + 0.01 * g.normal(0.0, 1.0, D.shape)) * np.where(out, gross, 1.0)
    constant = bool(g.uniform() < 0.3)
    c = np.ones(D.shape) if constant else g.uniform(0.0, 1.0, D.shape)
    d, c = _finish(d, c, D)
    return d, c, {"scale": s, "outlier_share": share, "outliers": out, "confidence": "constant" if constant
                  else "uniform", "noise": 0.01}


def affine_warp(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, Truth]:
    """Affine error per frame (scale σ 4 %, shift σ 2 % of the median depth), a smooth warp of RMS 1–2 %, holes (blobs,
    5–15 % of pixels), partly informative confidence. See the module docstring."""
    g = _rng(rng)
    D = np.asarray(depth_gt, np.float64)
    n, h, w = D.shape
    s = np.exp(g.normal(0.0, 0.04, n))
    med = float(np.median(D[D > 0])) if np.any(D > 0) else 1.0
    beta = np.asarray(g.normal(0.0, 0.02, n)) * med
    rms = np.asarray(g.uniform(0.01, 0.02, n))
    W = smooth_field(n, h, w, g, rms)
    hole_share = np.asarray(g.uniform(0.05, 0.15, n))
    holes = blob_mask(n, h, w, g, hole_share)
    d = s[:, None, None] * D * (1.0 + W) * (1.0 + 0.003 * g.normal(0.0, 1.0, D.shape)) + beta[:, None, None]
    with np.errstate(all="ignore"):
        e = d / (s[:, None, None] * D) - 1.0
    c = 0.5 * g.uniform(0.0, 1.0, D.shape) + 0.5 * np.exp(-np.abs(np.where(np.isfinite(e), e, 1.0)) / 0.02)
    d = np.where(holes, 0.0, d)
    d, c = _finish(d, c, D)
    return d, c, {"scale": s, "shift": beta, "warp_rms": rms, "hole_share": hole_share, "holes": holes}


def heavy_tail(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, Truth]:
    """Per-frame scale (σ 4 %), Student-t noise (ν 2.5, scale 0.6 %), a confidence monotone in the true
    error with noise. See the module docstring."""
    g = _rng(rng)
    D = np.asarray(depth_gt, np.float64)
    n = D.shape[0]
    s = np.exp(g.normal(0.0, 0.04, n))
    e = np.clip(1.0 + 0.006 * g.standard_t(2.5, D.shape), 0.3, 3.0) - 1.0
    d = s[:, None, None] * D * (1.0 + e)
    c = np.clip(np.exp(g.normal(0.0, 0.3, D.shape)) / (1.0 + (np.abs(e) / 0.01) ** 2), 0.001, 1.0)
    d, c = _finish(d, c, D)
    return d, c, {"scale": s, "rel_error": e, "nu": 2.5, "noise": 0.006}


MODELS: dict[str, ErrorModel] = {"gfm_tilt": gfm_tilt, "uninformative": uninformative, "affine_warp": affine_warp,
                                 "heavy_tail": heavy_tail}


def batch_starts(n: int, batch_size: int = 6, overlap: int = 1) -> list[int]:
    """First frame of every batch of ``n`` frames (0, B-o, 2(B-o), ... while a batch has ≥ 2 frames)."""
    step = batch_size - overlap
    return [s for s in range(0, n, step) if n - s >= 2]


def corrupt_batches(depth_gt: np.ndarray, model: str | ErrorModel, seed: int, batch_size: int = 6,
                    overlap: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Apply ``model`` per batch to depth (N, H, W): (depth (N, H, W) float32, confidence (N, H, W) float32,
    true scale (N,) of each frame's uploaded depth, batch index (N,) that frame's depth came from). A frame
    of two batches keeps the first batch's depth; batch k draws from ``default_rng([seed, k])``."""
    fn = MODELS[model] if isinstance(model, str) else model
    D = np.asarray(depth_gt)
    N = len(D)
    depth = np.zeros(D.shape, np.float32)
    conf = np.zeros(D.shape, np.float32)
    scale = np.full(N, np.nan)
    src = [-1] * N
    for k, s0 in enumerate(batch_starts(N, batch_size, overlap)):
        idx = np.arange(s0, min(s0 + batch_size, N))
        d, c, truth = fn(D[idx], np.random.default_rng([seed, k]))
        ts = np.asarray(truth["scale"])
        for j, i in enumerate(idx):
            if src[i] < 0:
                depth[i], conf[i], scale[i], src[i] = d[j], c[j], ts[j], k
    return depth, conf, scale, src
