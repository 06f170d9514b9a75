"""Where the precision of the held-out benchmark goes (issue 12, per-pixel noise and unflagged outliers): the
``uninformative`` and ``gfm_tilt`` error models of ``sim.depth_errors`` with one ingredient removed at a time,
registered next to the originals, then the benchmark (``bench.generalization``) run on them.

    .venv/bin/python docs/bench/noise_dev.py OUT SEEDS KINDS MODELS ROWS
    e.g. ... /tmp/noise-dev 2 rotation,flat uninformative,unin_noscale,unin_nonoise,unin_noout full

Variants (same draws otherwise): ``unin_noscale`` (s = 1), ``unin_nonoise`` (no 1 % noise), ``unin_noout`` (no
gross outliers), ``unin_onlyscale`` (scale alone), ``tilt_nonoise`` (gfm_tilt without its 0.5 % noise),
``tilt_noflying`` (gfm_tilt without flying pixels), ``heavy_noscale`` / ``tilt_noscale`` (heavy_tail /
gfm_tilt with their per-frame scale divided out: the oracle scales), ``exact`` and ``scale_only``
(``depth_correction_dev``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).parent))
import depth_correction_dev  # noqa: F401  (registers exact, scale_only, radial, common_radial)

from scarf_service.bench.generalization import bench_generalization
from scarf_service.sim import depth_errors as de


def _unin(scale: bool, noise: bool, outliers: bool):  # type: ignore[no-untyped-def]
    def model(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, dict]:
        g = de._rng(rng)
        D = np.asarray(depth_gt, np.float64)
        n = D.shape[0]
        s = np.exp(g.normal(0.0, 0.05, n))
        share = np.asarray(g.uniform(0.02, 0.03, n))
        out = g.uniform(0.0, 1.0, D.shape) < share[:, None, None]
        gross = np.exp(g.choice([-1.0, 1.0], D.shape) * g.uniform(0.15, 0.7, D.shape))
        nz = g.normal(0.0, 1.0, D.shape)
        s = s if scale else np.ones(n)
        d = s[:, None, None] * D * (1.0 + (0.01 * nz if noise else 0.0)) * np.where(out & outliers, gross, 1.0)
        constant = bool(g.uniform() < 0.3)
        c = np.ones(D.shape) if constant else g.uniform(0.0, 1.0, D.shape)
        d, c = de._finish(d, c, D)
        return d, c, {"scale": s}
    return model


def _tilt(noise: bool, flying: bool):  # type: ignore[no-untyped-def]
    def model(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, dict]:
        g = de._rng(rng)
        D = np.asarray(depth_gt, np.float64)
        n, h, w = D.shape
        s = np.exp(g.normal(0.0, 0.03, n))
        ab = g.normal(0.0, 0.02, (n, 2))
        x, y = de._coords(h, w)
        edges = de.depth_edges(D) & flying
        fg = ndimage.minimum_filter(np.where(D > 0, D, np.inf), size=(1, 3, 3), mode="nearest")
        bg = ndimage.maximum_filter(D, size=(1, 3, 3), mode="nearest")
        lam = g.uniform(0.0, 1.0, D.shape)
        Dt = np.where(edges, lam * fg + (1 - lam) * bg, D)
        tilt = 1.0 + ab[:, 0, None, None] * x + ab[:, 1, None, None] * y
        d = s[:, None, None] * Dt * tilt * (1.0 + (0.005 * g.normal(0.0, 1.0, D.shape) if noise else 0.0))
        c = np.where(edges, g.uniform(0.05, 0.4, D.shape), g.uniform(0.9, 1.0, D.shape))
        d, c = de._finish(d, c, D)
        return d, c, {"scale": s}
    return model


def _unscaled(name: str):  # type: ignore[no-untyped-def]
    """``name``'s depth with its per-frame scale divided out (the oracle scales)."""
    def model(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, dict]:
        d, c, truth = de.MODELS[name](depth_gt, rng)
        s = np.asarray(truth["scale"], np.float64)
        return (d / s[:, None, None]).astype(np.float32), c, {**truth, "scale": np.ones(len(s))}
    return model


VARIANTS = {"heavy_noscale": _unscaled("heavy_tail"), "tilt_noscale": _unscaled("gfm_tilt"),
            "unin_noscale": _unin(False, True, True), "unin_nonoise": _unin(True, False, True),
            "unin_noout": _unin(True, True, False), "unin_onlyscale": _unin(True, False, False),
            "unin_onlynoise": _unin(False, True, False),
            "tilt_nonoise": _tilt(False, True), "tilt_noflying": _tilt(True, False)}
de.MODELS.update({k: v for k, v in VARIANTS.items() if k not in de.MODELS})

if __name__ == "__main__":
    out, seeds, kinds, models, rows = sys.argv[1:6]
    bench_generalization("default", Path(out), seeds=int(seeds), kinds=kinds.split(","), models=models.split(","),
                         rows=rows.split(","), ablation_seeds=0, jobs=1)
