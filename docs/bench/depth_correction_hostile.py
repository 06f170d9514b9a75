"""The held-out benchmark (``scarf_service.bench.generalization``) with the hostile depth-error models of
``depth_correction_dev.py`` (radial, common_radial, exact, scale_only) registered, for the depth-correction rows.

    .venv/bin/python docs/bench/depth_correction_hostile.py OUT SEEDS KINDS MODELS ROWS
    e.g. ... /tmp/hostile 2 room,flat,rotation radial,common_radial,exact,scale_only dc=off,dc=tilt
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import depth_correction_dev  # noqa: F401  (registers the hostile models in sim.depth_errors.MODELS)

from scarf_service.bench.generalization import bench_generalization

if __name__ == "__main__":
    out, seeds, kinds, models, rows = sys.argv[1:6]
    bench_generalization("default", Path(out), seeds=int(seeds), kinds=kinds.split(","), models=models.split(","),
                         rows=rows.split(","), jobs=2)
