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
