"""Which part of the held-out ``affine_warp`` model (``sim.depth_errors``) costs the precision (issue 12): variants
with some of its components removed, registered in ``sim.depth_errors.MODELS`` for the held-out benchmark. Every
variant draws the random numbers in the order of ``affine_warp`` and then leaves out what its name says is off.
NOTE: the benchmark seeds each (kind, model, seed) with ``crc32("kind/model/seed")``, so two variants of one seed
get different draws (another scale, warp, ...): the rows differ in the components AND in the draws; compare means
over seeds.

- ``aw_scale``: d = s D (1 + 0.003 n) (the per-frame scale alone; what one scale per frame can represent)
- ``aw_shift``: + beta (the affine shift, 2 % of the batch's median depth)
- ``aw_warp``: s D (1 + W) (1 + 0.003 n) (the smooth warp alone)
- ``aw_holes``: s D (1 + 0.003 n) with the holes
- ``aw_shift_warp``: the whole model without the holes

Confidence as ``affine_warp`` (0.5 U(0, 1) + 0.5 exp(-|e| / 0.02), e the relative error of the variant).

    OMP_NUM_THREADS=1 .venv/bin/python docs/bench/affine_components.py OUT SEEDS KINDS MODELS ROWS
    e.g. ... /tmp/aw 2 room,rotation aw_scale,aw_shift,aw_warp,aw_holes,affine_warp full
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import depth_correction_dev  # noqa: F401  (registers the hostile models: exact, scale_only, radial, ...)

from scarf_service.sim import depth_errors as de


def affine_variant(shift: bool, warp: bool, holes: bool) -> de.ErrorModel:
    """``affine_warp`` with only the components switched on (the same random draws in every variant)."""

    def model(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, de.Truth]:
        g = de._rng(rng)
        D = np.asarray(depth_gt, np.float64)
        n, h, w = D.shape
        s = np.exp(g.normal(0.0, 0.04, n))
        med = float(np.median(D[D > 0])) if np.any(D > 0) else 1.0
        beta = np.asarray(g.normal(0.0, 0.02, n)) * med * float(shift)
        rms = np.asarray(g.uniform(0.01, 0.02, n))
        W = de.smooth_field(n, h, w, g, rms) * float(warp)
        hole_share = np.asarray(g.uniform(0.05, 0.15, n))
        hole = de.blob_mask(n, h, w, g, hole_share) & holes
        d = s[:, None, None] * D * (1.0 + W) * (1.0 + 0.003 * g.normal(0.0, 1.0, D.shape)) + beta[:, None, None]
        with np.errstate(all="ignore"):
            e = d / (s[:, None, None] * D) - 1.0
        c = 0.5 * g.uniform(0.0, 1.0, D.shape) + 0.5 * np.exp(-np.abs(np.where(np.isfinite(e), e, 1.0)) / 0.02)
        d = np.where(hole, 0.0, d)
        d, c = de._finish(d, c, D)
        return d, c, {"scale": s, "shift": beta, "warp_rms": rms * float(warp), "holes": hole}

    return model


VARIANTS: dict[str, de.ErrorModel] = {
    "aw_scale": affine_variant(False, False, False),
    "aw_shift": affine_variant(True, False, False),
    "aw_warp": affine_variant(False, True, False),
    "aw_holes": affine_variant(False, False, True),
    "aw_shift_warp": affine_variant(True, True, False),
}
de.MODELS.update({k: v for k, v in VARIANTS.items() if k not in de.MODELS})

if __name__ == "__main__":
    from scarf_service.bench.generalization import bench_generalization

    out, seeds, kinds, models, rows = sys.argv[1:6]
    bench_generalization("default", Path(out), seeds=int(seeds), kinds=kinds.split(","), models=models.split(","),
                         rows=rows.split(","), jobs=1)
