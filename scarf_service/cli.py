"""The `scarf` command line: serve, worker, replay, demo, map, eval, bench, openapi, version."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from scarf_service import __version__

if TYPE_CHECKING:
    from scarf_service.config import Settings


def _settings(args: argparse.Namespace) -> Settings:
    from scarf_service.config import load_settings

    over: dict[str, object] = {}
    for name in ("host", "port", "data_dir"):
        v = getattr(args, name, None)
        if v is not None:
            over[name] = v
    return load_settings(**over)


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from scarf_service.config import warn_unknown_env
    from scarf_service.http.app import check_bind, create_app
    from scarf_service.logs import setup_logging

    settings = _settings(args)
    setup_logging(settings.log_format, settings.log_level)
    warn_unknown_env()
    check_bind(settings)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_config=None,
                access_log=False, timeout_graceful_shutdown=10)
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from scarf_service.config import warn_unknown_env
    from scarf_service.logs import setup_logging

    settings = _settings(args)
    setup_logging(settings.log_format, settings.log_level)
    warn_unknown_env()
    if settings.embedded:
        print("scarf worker: SCARF_REDIS_URL is not set. In the embedded mode `scarf serve` runs its own "
              "workers; set SCARF_REDIS_URL to run separate workers.", file=sys.stderr)
        return 2
    from scarf_service.worker import run_worker

    return run_worker(settings, args.kinds or settings.worker_kinds)


def cmd_replay(args: argparse.Namespace) -> int:
    from scarf_service.replay import replay

    config = json.loads(args.config) if args.config else {}
    replay(args.source, url=args.url, api_key=args.api_key or os.environ.get("SCARF_API_KEY"), out=args.out,
           name=args.name, config=config, with_depth=not args.no_depth, limit=args.limit)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from scarf_service.replay import demo

    config = json.loads(args.config) if args.config else {}
    return demo(args.source, out=Path(args.out), port=args.port, config=config, keep_serving=args.keep_serving,
                with_depth=not args.no_depth, limit=args.limit)


def cmd_map(args: argparse.Namespace) -> int:
    from scarf_service.offline import run_offline

    config = {}
    if args.config:
        p = Path(args.config)
        config = json.loads(p.read_text()) if p.exists() else json.loads(args.config)
    run_offline(args.source, Path(args.out), config=config, with_depth=not args.no_depth, limit=args.limit)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from scarf_service.eval.cli import run_eval

    return run_eval(args)


def cmd_bench(args: argparse.Namespace) -> int:
    from scarf_service.bench.cli import run_bench

    return run_bench(args)


def cmd_openapi(args: argparse.Namespace) -> int:
    from scarf_service.openapi import openapi_json

    text = openapi_json()
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def cmd_version(args: argparse.Namespace) -> int:
    print(f"scarf {__version__}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scarf", description="Dense, scale-consistent mapping service (ScaRF).")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("serve", help="run the HTTP API (with embedded workers unless SCARF_REDIS_URL is set)")
    s.add_argument("--host", help="bind address (SCARF_HOST, default 127.0.0.1)")
    s.add_argument("--port", type=int, help="port (SCARF_PORT, default 8000)")
    s.add_argument("--data-dir", dest="data_dir", help="data directory (SCARF_DATA_DIR)")
    s.set_defaults(func=cmd_serve)

    s = sub.add_parser("worker", help="consume jobs from the Redis queue (distributed mode)")
    s.add_argument("--kinds", help="comma list of job kinds: depth,submap,map,assemble (default: all)")
    s.add_argument("--data-dir", dest="data_dir", help="data directory shared with the API")
    s.set_defaults(func=cmd_worker)

    def dataset_args(s: argparse.ArgumentParser) -> None:
        s.add_argument("source", nargs="?", default="synthetic:room",
                       help="dataset: synthetic:room|corridor|open[?frames=N&seed=S], a 7-Scenes or TUM folder")
        s.add_argument("--config", help="map config as JSON (or, for `map`, a JSON file)")
        s.add_argument("--no-depth", action="store_true", help="do not upload sensor depth (use a depth model)")
        s.add_argument("--limit", type=int, help="use only the first N frames")

    s = sub.add_parser("replay", help="upload a dataset to a running server and download the map")
    dataset_args(s)
    s.add_argument("--url", default="http://127.0.0.1:8000")
    s.add_argument("--api-key", help="API key (or SCARF_API_KEY)")
    s.add_argument("--name", help="map name")
    s.add_argument("--out", default="out", help="where map.ply, trajectory.txt and report.json go")
    s.set_defaults(func=cmd_replay)

    s = sub.add_parser("demo", help="start an embedded server, map a sequence through the HTTP API, write outputs")
    dataset_args(s)
    s.add_argument("--out", default="out/demo")
    s.add_argument("--port", type=int, default=0, help="port (0 = a free one)")
    s.add_argument("--keep-serving", action="store_true", help="keep the server (and viewer) running afterwards")
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("map", help="run the full pipeline offline on a dataset (no server)")
    dataset_args(s)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_map)

    s = sub.add_parser("eval", help="evaluate a map .ply and/or a trajectory against ground truth")
    s.add_argument("--map", dest="map_ply", help="reconstructed map .ply")
    s.add_argument("--trajectory", help="estimated trajectory (TUM)")
    s.add_argument("--gt", required=True, help="ground truth: a dataset source (synthetic:…, 7-Scenes folder) "
                                               "or a TUM trajectory file")
    s.add_argument("--threshold", type=float, default=0.03, help="precision/recall threshold (m)")
    s.add_argument("--voxel", type=float, default=0.02, help="voxel size before evaluation (m)")
    s.add_argument("--sim3", action="store_true", help="ATE with Sim(3) alignment (default SE(3))")
    s.add_argument("--json", dest="json_out", help="write the metrics JSON here")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("bench", help="benchmarks: runtime, quality, service, throughput, generalization")
    s.add_argument("suite", choices=["runtime", "quality", "service", "throughput", "generalization"])
    s.add_argument("--size", choices=["small", "default"], default="default")
    s.add_argument("--out", default="docs/bench", help="folder for markdown tables and plots")
    from scarf_service.bench.generalization_args import GENERALIZATION_HELP, add_generalization_arguments

    add_generalization_arguments(s.add_argument_group("generalization", GENERALIZATION_HELP))
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("openapi", help="print the OpenAPI document")
    s.add_argument("--out")
    s.set_defaults(func=cmd_openapi)

    s = sub.add_parser("version", help="print the version")
    s.set_defaults(func=cmd_version)
    return p


def main(argv: list[str] | None = None) -> int:
    # Before numpy is imported: no madvise(MADV_HUGEPAGE) on large arrays. With the kernel's THP in "madvise"
    # mode the first gigabyte a process touches then stalls in page compaction (measured here: a 10 M point
    # global map assembly 4.8 s -> 2.0 s in a fresh process; 1 GB first allocation 4.0 -> 0.4 s).
    os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
    from scarf_service.process import tune_allocator

    tune_allocator()
    args = build_parser().parse_args(argv)
    from scarf_service.errors import ConfigError, ScarfError

    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"scarf: configuration error: {e}", file=sys.stderr)
        return 2
    except ScarfError as e:
        print(f"scarf: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
