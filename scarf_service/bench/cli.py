"""``scarf bench runtime|quality|service|throughput|generalization [--size small|default] [--out DIR]``.

Each suite writes ``<suite>.json`` (raw results) and ``<suite>.md`` (the tables of ``docs/benchmarks.md``)
into ``--out`` and prints the markdown. ``runtime`` and ``quality`` live here; ``service`` and ``throughput``
are imported lazily from their own modules (``bench.service.bench_service``, ``bench.throughput.bench_throughput``).
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import sys
from pathlib import Path

from scarf_service.errors import ConfigError

#: suite -> (module, benchmark function, markdown function or None)
EXTERNAL_SUITES = {
    "service": ("scarf_service.bench.service", "bench_service", "markdown"),
    "throughput": ("scarf_service.bench.throughput", "bench_throughput", "markdown"),
}


def _external(suite: str, size: str, out: Path) -> str:
    """Run a suite owned by another module; its result dict goes to ``<suite>.json``."""
    mod_name, fn_name, md_name = EXTERNAL_SUITES[suite]
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        raise ConfigError(f"benchmark suite {suite!r} is not available ({mod_name}: {e})") from None
    fn = getattr(mod, fn_name, None)
    if fn is None:
        raise ConfigError(f"benchmark suite {suite!r}: {mod_name} has no {fn_name}()")
    res = fn(size=size, out=out) if "out" in inspect.signature(fn).parameters else fn(size=size)
    md_fn = getattr(mod, md_name, None)
    text = md_fn(res) if callable(md_fn) and isinstance(res, dict) else "```\n" + json.dumps(res, indent=2) + "\n```\n"
    (out / f"{suite}.json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    (out / f"{suite}.md").write_text(text)
    return text


GENERALIZATION_HELP = """Held-out generalization benchmark (issue 12): scenes from sim.worlds x depth-error models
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
    p.add_argument("--rows", help="comma list of full,direct,noframe,nosubmap,nofusion (default: full,direct on "
                                  "every seed and the ablation rows on --ablation-seeds seeds)")
    p.add_argument("--ablation-seeds", type=int, help="seeds that also run the ablation rows (default 2)")
    p.add_argument("--jobs", type=int, default=2, help="parallel processes, one (kind, seed) each (default 2)")
    p.add_argument("--no-cache", action="store_true", help="render every world again (no on-disk cache)")


def run_bench(args: argparse.Namespace) -> int:
    """Entry point of ``scarf bench`` (arguments from ``scarf_service.cli``)."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.suite == "runtime":
        from scarf_service.bench.runtime import bench_runtime, markdown

        text = markdown(bench_runtime(args.size, out))
    elif args.suite == "quality":
        from scarf_service.bench.quality import bench_quality, markdown

        text = markdown(bench_quality(args.size, out))
    elif args.suite == "generalization":  # options: bench.generalization.add_arguments
        from scarf_service.bench.generalization import markdown as gen_markdown
        from scarf_service.bench.generalization import run_from_args

        text = gen_markdown(run_from_args(args))
    elif args.suite in EXTERNAL_SUITES:
        text = _external(args.suite, args.size, out)
    else:
        raise ConfigError(f"unknown benchmark suite {args.suite!r}")
    sys.stdout.write(text)
    print(f"\nresults: {out}/{args.suite}.json, {out}/{args.suite}.md", file=sys.stderr)
    return 0
