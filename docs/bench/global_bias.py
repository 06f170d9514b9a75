"""The held-out benchmark (``scarf_service.bench.generalization``) with two hostile depth-error models registered:
``bias108`` / ``bias093`` = ``gfm_tilt`` with one scale factor (1.08 / 0.93) for the whole sequence, as a GFM that is
off by the same amount on every frame of an unfamiliar scene. A stage that assumes the depth is right on average over
a batch fails here (see docs/benchmarks.md, `frame_scale_max_common`).

    OMP_NUM_THREADS=1 .venv/bin/python docs/bench/global_bias.py OUT SEEDS KINDS MODELS ROWS
    e.g. ... /tmp/bias 1 room,flat,rotation bias108,bias093 full,set:frame_scale_max_common=0.03
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from scarf_service.bench.generalization import bench_generalization
from scarf_service.sim import depth_errors as de


def _biased(factor: float) -> de.ErrorModel:
    def model(depth_gt: np.ndarray, rng: np.random.Generator | int) -> tuple[np.ndarray, np.ndarray, de.Truth]:
        d, c, truth = de.gfm_tilt(depth_gt, rng)
        truth = {**truth, "scale": np.asarray(truth["scale"]) * factor, "bias": factor}
        return (d * factor).astype(np.float32), c, truth

    return model


de.MODELS["bias108"] = _biased(1.08)
de.MODELS["bias093"] = _biased(0.93)

if __name__ == "__main__":
    out, seeds, kinds, models, rows = sys.argv[1:6]
    bench_generalization("default", Path(out), seeds=int(seeds), kinds=kinds.split(","), models=models.split(","),
                         rows=rows.split(","), jobs=2)
