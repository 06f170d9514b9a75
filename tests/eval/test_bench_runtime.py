"""`scarf bench runtime --size small`: every part runs and the tables are written (structure, not timings)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from scarf_service.bench.runtime import server_memory
from scarf_service.cli import build_parser


@pytest.mark.slow
def test_server_memory_reads_the_serving_process() -> None:
    res = server_memory(50_000)
    assert res["submaps"] == 1 and res["ply_bytes"] > 50_000 * 15
    assert res["peak_rss_mib"] >= res["idle"]["vmrss_mib"] > 10


@pytest.mark.slow
def test_bench_runtime_small_writes_tables(tmp_path: Path) -> None:
    args = build_parser().parse_args(["bench", "runtime", "--size", "small", "--out", str(tmp_path)])
    assert args.func(args) == 0
    res = json.loads((tmp_path / "runtime.json").read_text())
    st = res["stages"]
    assert st["omp_num_threads"] == "1"
    for key in ("frame_scale", "filter_backproject"):
        assert math.isfinite(st[key]["median_ms"]) and st[key]["median_ms"] > 0
    assert st["fusion"]["n_points"] > 0 and st["matching_analytic"]["pairs"] > 0
    assert [r["backend"] for r in res["depth"]] == ["uploaded"] and res["depth"][0]["median_s"] > 0
    assert res["map"]["ply"]["bytes_per_point"] > 0
    assert res["real_run"]["uploaded"]["submaps"] >= 2
    assert res["server_memory"]["peak_rss_mib"] > 0
    md = (tmp_path / "runtime.md").read_text()
    for text in ("frame-scale optimization", "fusion", "window optimization", "server peak RSS", "| total |"):
        assert text in md, text


def test_bench_cli_dispatches_external_suites(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sys
    import types

    from scarf_service.bench import cli as bench_cli
    from scarf_service.errors import ConfigError

    fake = types.ModuleType("fake_suite")
    fake.bench_fake = lambda size: {"size": size, "value": 1}  # type: ignore[attr-defined]
    fake.markdown = lambda res: f"| size | {res['size']} |\n"  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "fake_suite", fake)
    monkeypatch.setitem(bench_cli.EXTERNAL_SUITES, "service", ("fake_suite", "bench_fake", "markdown"))
    args = build_parser().parse_args(["bench", "service", "--size", "small", "--out", str(tmp_path)])
    assert args.func(args) == 0
    assert json.loads((tmp_path / "service.json").read_text()) == {"size": "small", "value": 1}
    assert (tmp_path / "service.md").read_text() == "| size | small |\n"
    monkeypatch.setitem(bench_cli.EXTERNAL_SUITES, "service", ("no_such_module_here", "bench_fake", "markdown"))
    with pytest.raises(ConfigError, match="not available"):
        bench_cli.run_bench(args)
