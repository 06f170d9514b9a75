"""The `scarf` command line: serve, worker, replay, status, download, trajectory, demo, map, eval, bench, openapi,
version."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scarf_service import __version__

if TYPE_CHECKING:
    from scarf_service.client import ScarfClient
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
    from scarf_service.process import start_trimming

    start_trimming()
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
    from scarf_service.process import start_trimming
    from scarf_service.worker import run_worker

    start_trimming()
    return run_worker(settings, args.kinds or settings.worker_kinds)


def _config_json(text: str | None) -> dict[str, Any]:
    """``--config`` as a JSON object; a ConfigError (one line, exit 2) when it is not one."""
    from scarf_service.errors import ConfigError

    if not text:
        return {}
    try:
        config = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"--config is not valid JSON ({e.msg} at line {e.lineno} column {e.colno}): "
                          f"{text[:80]!r}") from None
    if not isinstance(config, dict):
        raise ConfigError(f"--config must be a JSON object like '{{\"batch_size\": 6}}', got {text[:80]!r}")
    return config


def _client(args: argparse.Namespace) -> ScarfClient:
    from scarf_service.client import ScarfClient

    return ScarfClient(args.url, args.api_key or os.environ.get("SCARF_API_KEY"))


def cmd_replay(args: argparse.Namespace) -> int:
    from scarf_service.errors import ConfigError
    from scarf_service.replay import replay, summary

    config = _config_json(args.config)
    if args.map_id and args.resume:
        raise ConfigError("give --map-id or --resume, not both")
    if args.rate is not None and args.rate <= 0:
        raise ConfigError(f"--rate must be above 0 Hz, got {args.rate}")
    if args.concurrency < 1:
        raise ConfigError(f"--concurrency must be at least 1, got {args.concurrency}")
    if args.loop and not args.trajectory_update:
        raise ConfigError("--loop needs --trajectory-update FILE (the corrected poses that go with it)")
    loops = []
    for pair in args.loop or []:
        a, sep, b = pair.partition(",")
        if not sep or not a.strip() or not b.strip():
            raise ConfigError(f"--loop takes two keyframe ids as A,B; got {pair!r}")
        loops.append((a.strip(), b.strip()))
    report = replay(args.source, url=args.url, api_key=args.api_key or os.environ.get("SCARF_API_KEY"),
                    out=args.out, name=args.name, config=config, with_depth=not args.no_depth, limit=args.limit,
                    map_id=args.map_id, resume=args.resume, rate=args.rate, concurrency=args.concurrency,
                    trajectory_update=args.trajectory_update, update_at=args.at, loops=loops)
    print(summary(report, Path(args.out).resolve()))
    return 0 if report["submaps"]["failed"] == 0 else 1


def cmd_status(args: argparse.Namespace) -> int:
    client = _client(args)
    try:
        st = client.map_status(args.map_id)
    finally:
        client.close()
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    kf, sm = st["keyframes"], st["submaps"]
    print(f"map {st['map_id']} ({st.get('name') or 'no name'}): {'idle' if st['idle'] else 'working'}")
    print(f"keyframes: {kf['received']} received, {kf['selected']} selected")
    print(f"submaps:   {sm['total']} total, {sm['done']} done, {sm['pending']} pending, "
          f"{sm['processing']} processing, {sm['failed']} failed")
    print(f"versions:  map {st['map_version']}, trajectory {st['trajectory_version']}")
    if st.get("stalled_submaps"):
        print(f"stalled:   {', '.join(st['stalled_submaps'])}")
    if st.get("last_error"):
        print(f"last error: {st['last_error']}")
    return 0


def cmd_download(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    client = _client(args)
    try:
        if args.submap:
            url, params = f"/v1/maps/{args.map_id}/submaps/{args.submap}/points.ply", None
        else:
            url, params = f"/v1/maps/{args.map_id}/map.ply", {"voxel_size": args.voxel_size}
        nbytes = client.download(url, out, params=params)
    finally:
        client.close()
    print(f"{out}: {nbytes} bytes")
    return 0


def cmd_trajectory(args: argparse.Namespace) -> int:
    client = _client(args)
    try:
        if args.put:
            path = Path(args.put)
            if not path.is_file():
                from scarf_service.errors import ConfigError

                raise ConfigError(f"--put {args.put}: no such file")
            version = client.put_trajectory_file(args.map_id, path)
            print(f"map {args.map_id}: trajectory version {version}")
        else:
            sys.stdout.write(client.trajectory_tum(args.map_id))
    finally:
        client.close()
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from scarf_service.replay import demo

    config = _config_json(args.config)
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
                       help="dataset: synthetic:room|corridor|open[?frames=N&seed=S], a 7-Scenes, TUM or posed "
                            "folder, a ROS 1 .bag or a ROS 2 bag folder[?image=TOPIC&pose=TOPIC|tf...]")
        s.add_argument("--config", help="map config as JSON (or, for `map`, a JSON file)")
        s.add_argument("--no-depth", action="store_true", help="do not upload sensor depth (use a depth model)")
        s.add_argument("--limit", type=int, help="use only the first N frames")

    def server_args(s: argparse.ArgumentParser) -> None:
        s.add_argument("--url", default="http://127.0.0.1:8000", help="the server (default http://127.0.0.1:8000)")
        s.add_argument("--api-key", help="API key (or SCARF_API_KEY)")

    s = sub.add_parser("replay", help="upload a dataset to a running server and download the map")
    dataset_args(s)
    server_args(s)
    s.add_argument("--name", help="map name (default 'replay SOURCE')")
    s.add_argument("--out", default="out", help="where map.ply, trajectory.txt and report.json go")
    s.add_argument("--map-id", help="continue into this existing map (keyframes already there are skipped by "
                                    "the server: a re-sent keyframe is answered 200)")
    s.add_argument("--resume", action="store_true",
                   help="continue into the newest map called --name (or the default name); a new map if none")
    s.add_argument("--rate", type=float, metavar="HZ", help="upload at most HZ keyframes per second")
    s.add_argument("--concurrency", type=int, default=1, metavar="N",
                   help="uploads in flight at most (a session's new keyframes still go in order, as the server "
                        "batches them in arrival order; default 1)")
    s.add_argument("--trajectory-update", metavar="FILE",
                   help="corrected poses to send (TUM lines matched by timestamp, or .json with keyframe ids and "
                        "loop_closures), restricted to the keyframes uploaded by then")
    s.add_argument("--at", type=int, metavar="FRAME", help="send --trajectory-update after FRAME frames were "
                                                          "uploaded (default: after all)")
    s.add_argument("--loop", action="append", metavar="A,B",
                   help="a loop-closure pair of keyframe ids sent with --trajectory-update (repeatable)")
    s.set_defaults(func=cmd_replay)

    s = sub.add_parser("status", help="print a map's status")
    s.add_argument("map_id", metavar="MAP_ID")
    server_args(s)
    s.add_argument("--json", action="store_true", help="the whole status as JSON")
    s.set_defaults(func=cmd_status)

    s = sub.add_parser("download", help="download a map's fused PLY (streamed; resumes a partial OUT.part)")
    s.add_argument("map_id", metavar="MAP_ID")
    server_args(s)
    s.add_argument("--out", default="map.ply", help="the file to write (default map.ply)")
    s.add_argument("--voxel-size", type=float, default=0.02, help="voxel size of the fused map (m)")
    s.add_argument("--submap", help="download this submap's points.ply instead of the fused map")
    s.set_defaults(func=cmd_download)

    s = sub.add_parser("trajectory", help="print a map's trajectory (TUM) or send corrected poses")
    s.add_argument("map_id", metavar="MAP_ID")
    server_args(s)
    s.add_argument("--put", metavar="FILE", help="send FILE as a trajectory update: .json as JSON "
                                                 "({\"poses\": [...], \"loop_closures\": [...]}), else TUM lines")
    s.set_defaults(func=cmd_trajectory)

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
    s.add_argument("--confidence-percentile", type=float, metavar="P",
                   help="leave out map points below this confidence percentile first (default: none; the "
                        "service's map.ply is filtered already)")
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
        from scarf_service.client import ApiError

        if isinstance(e, ApiError):  # problem+json: its detail, not the request line
            print(f"scarf: the server answered {e.status_code}: {e.detail}", file=sys.stderr)
        else:
            print(f"scarf: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception as e:
        import httpx

        if not isinstance(e, httpx.TransportError):
            raise
        where = getattr(args, "url", None) or "the server"
        if isinstance(e, httpx.ConnectError):
            print(f"scarf: cannot reach the scarf server at {where} ({e}); is `scarf serve` running there?",
                  file=sys.stderr)
        elif isinstance(e, httpx.TimeoutException):
            print(f"scarf: the scarf server at {where} did not answer in time ({type(e).__name__})", file=sys.stderr)
        else:  # the server went away mid-run
            print(f"scarf: lost the connection to the scarf server at {where}: {type(e).__name__}: {e}",
                  file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
