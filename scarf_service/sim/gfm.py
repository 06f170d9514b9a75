"""Geometric-foundation-model (GFM) depth error simulator: exact depth in, GFM-like depth + confidence out.

Error model per frame i and pixel x (all multiplicative, i.e. relative to depth), seeded and vectorized:

    d(x) = d_gt(x) · s_i · (1 + D_i(x)) · (1 + σ_i(x) ε(x)),   ε ~ N(0, 1)

- ``s_i = exp(N(0, (m·scale_sigma)²))``: per-frame scale error (the inconsistency ScaRF's frame-level
  optimization removes).
- ``D_i``: smooth low-frequency distortion, a sum of 4 random plane waves of at most 1.5 cycles per
  image, RMS ``m·distortion``.
- ``σ_i(x) = m·noise·h_i(x)·(1 + edge_gain·edge(x))``: heteroscedastic noise; ``h_i`` a smooth random
  field in [0.3, 2.3] (mean ≈ 1), larger next to depth edges.
- flying pixels: at depth edges (log-depth jump > ``edge_threshold`` to a 3x3 neighbour), a share
  ``flying`` of the pixels takes a random mix of the nearest and farthest neighbouring depth.
- confidence ``c(x) = exp(-(σ_i(x) + |D_i(x)|) / (m·noise)) · exp(N(0, 0.1²))``, ×0.1 on flying
  pixels, 0 where the depth is invalid: it is higher where the expected error is lower (negative
  correlation with the error left after removing the per-frame scale; the scale error itself is
  invisible to confidence).

Batch-size effect: every level is multiplied by ``m = (1 + 6/b) / (1 + 6/6)`` for batch size ``b`` —
1.0 at the default 6, 0.77 at 11, 3.5 for single frames — smaller batches give worse depth, as the
paper's batch-size study reports for DA3.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from scarf_service.errors import InvalidInputError

REFERENCE_BATCH = 6
BATCH_GAIN = 6.0
#: Names of the error-level keyword arguments of ``simulate_gfm_depth``.
GFM_LEVELS: tuple[str, ...] = ("scale_sigma", "distortion", "noise", "flying", "edge_threshold", "edge_gain")


def batch_multiplier(batch_size: int) -> float:
    """Error-level multiplier for ``batch_size`` frames per GFM call (1.0 at ``REFERENCE_BATCH``)."""
    if batch_size < 1:
        raise InvalidInputError(f"batch_size must be >= 1, got {batch_size}")
    return (1.0 + BATCH_GAIN / batch_size) / (1.0 + BATCH_GAIN / REFERENCE_BATCH)


def _smooth_field(rng: np.random.Generator, n: int, h: int, w: int, waves: int = 4,
                  max_cycles: float = 1.5) -> np.ndarray:
    """Unit-RMS smooth random fields (n, h, w): sums of ``waves`` plane waves of <= ``max_cycles`` cycles."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    u /= max(w, 1)
    v /= max(h, 1)
    f = rng.uniform(-max_cycles, max_cycles, (n, waves, 2)).astype(np.float32)
    ph = rng.uniform(0, 2 * np.pi, (n, waves)).astype(np.float32)
    arg = 2 * np.pi * (f[..., 0, None, None] * u + f[..., 1, None, None] * v) + ph[..., None, None]
    field = np.cos(arg).sum(axis=1)  # (n, h, w)
    rms = np.sqrt(np.mean(field**2, axis=(1, 2), keepdims=True)) + 1e-12
    return field / rms


def simulate_gfm_depth(depth_gt: np.ndarray, *, seed: int, batch_size: int = REFERENCE_BATCH,
                       scale_sigma: float = 0.05, distortion: float = 0.02, noise: float = 0.01,
                       flying: float = 0.5, edge_threshold: float = 0.1, edge_gain: float = 2.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (N, h, w) (metres, 0 invalid) -> (depth (N, h, w) float32, confidence (N, h, w)
    float32 > 0 on valid pixels). See the module docstring for the model; same seed -> same output."""
    d = np.asarray(depth_gt, np.float32)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3:
        raise InvalidInputError(f"depth_gt must be (N, h, w), got {np.shape(depth_gt)}")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise InvalidInputError("depth_gt must be finite and >= 0 (0 = invalid)")
    if min(scale_sigma, distortion, noise, flying, edge_gain) < 0 or not 0 <= flying <= 1:
        raise InvalidInputError("GFM error levels must be >= 0 (flying in [0, 1])")
    n, h, w = d.shape
    m = batch_multiplier(batch_size)
    rng = np.random.default_rng(seed)
    valid = d > 0

    # depth edges: log-depth jump to any valid 3x3 neighbour
    big = np.float32(np.finfo(np.float32).max)
    dmax = ndimage.maximum_filter(d, size=(1, 3, 3), mode="nearest")
    dmin = ndimage.minimum_filter(np.where(valid, d, big), size=(1, 3, 3), mode="nearest")
    with np.errstate(divide="ignore", invalid="ignore"):
        jump = np.where(valid, np.log(np.maximum(dmax, 1e-6) / np.maximum(np.minimum(dmin, d), 1e-6)), 0.0)
    edge = valid & (jump > edge_threshold)

    scale = np.exp(rng.normal(0.0, m * scale_sigma, n)).astype(np.float32)
    distort = (m * distortion) * _smooth_field(rng, n, h, w)
    hetero = 0.3 + 2.0 * (0.5 + 0.5 * np.tanh(_smooth_field(rng, n, h, w, waves=6, max_cycles=3.0)))
    sigma = (m * noise) * hetero * (1.0 + edge_gain * edge)
    eps = rng.standard_normal((n, h, w)).astype(np.float32)
    out = d * scale[:, None, None] * (1.0 + distort) * (1.0 + sigma * eps)

    fly = edge & (rng.random((n, h, w)) < flying)
    mix = rng.random((n, h, w)).astype(np.float32)
    lo = np.minimum(dmin, d)
    fly_depth = (lo + mix * (dmax - lo)) * scale[:, None, None]
    out = np.where(fly, fly_depth, out)

    ref = max(m * noise, 1e-9)
    conf = np.exp(-(sigma + np.abs(distort)) / ref) * np.exp(rng.normal(0.0, 0.1, (n, h, w)))
    conf = np.where(fly, 0.1 * conf, conf)
    out = np.where(valid & (out > 0), out, 0.0).astype(np.float32)
    conf = np.where(out > 0, conf, 0.0).astype(np.float32)
    return out, conf
