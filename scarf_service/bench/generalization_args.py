"""The command-line options of ``scarf bench generalization`` (``bench.generalization``), in a module of their
own with no heavy imports: the parser of every ``scarf`` command is built with them."""

from __future__ import annotations

import argparse

GENERALIZATION_HELP = """Held-out generalization benchmark (issue 12): scenes from bench.worlds x depth-error models
from sim.depth_errors, mapped through the service (bench.quality.map_frames); the union of submaps (no extra
filter) and the fused map scored at 3 cm against the exact surface; mean and worst seed. --size default: 5 kinds
x 4 models x 10 seeds x 21 frames, rows full + direct on every seed, the three ablation rows on seeds 0-1 (520
mapped runs) in two processes (--jobs 2). Measured CPU: about 8 s per mapped 21-frame run, so the default takes
about 30-35 minutes on the 2-core box alone (more when shared: 200 runs took 36 minutes at load 11-14); for a
run of about 12 minutes use --seeds 5 --ablation-seeds 0 (200 runs: the seeds of the published baseline).
Rendered worlds are cached (~/.cache/scarf/worlds, keyed by the renderer's source); the first run renders them.
--size small: 2 kinds x 2 models x 1 seed x 11 frames (under a minute alone; the test suite runs it)."""


def add_generalization_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The options of ``scarf bench generalization`` (also ``python -m scarf_service.bench.generalization``);
    no heavy imports here: the parser of every ``scarf`` command is built with them."""
    p.add_argument("--seeds", type=int, help="seeds per kind (default 10; small 1)")
    p.add_argument("--kinds", help="comma list of closeup,room,rotation,flat,open")
    p.add_argument("--models", help="comma list of gfm_tilt,uninformative,affine_warp,heavy_tail")
    p.add_argument("--rows", help="comma list of full,direct,noframe,nosubmap,nofusion, dc=MODE (depth_correction), "
                                  "dn=on / dn=off (denoise) and set:KEY=VALUE+KEY=VALUE (MapConfig fields, on every "
                                  "seed) (default: full,direct on every seed and the ablation rows on --ablation-seeds "
                                  "seeds)")
    p.add_argument("--ablation-seeds", type=int, help="seeds that also run the ablation rows (default 2)")
    p.add_argument("--jobs", type=int, default=2, help="parallel processes, one (kind, seed) each (default 2)")
    p.add_argument("--no-cache", action="store_true", help="render every world again (no on-disk cache)")
