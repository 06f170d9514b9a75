"""`scarf bench service --size small` runs end to end against a real server (figures: docs/benchmarks.md)."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from scarf_service.bench.service import bench_service, markdown

pytestmark = pytest.mark.slow  # the API benchmark smoke test


def test_service_benchmark_small(tmp_path: Path) -> None:
    res = bench_service("small", out=tmp_path)
    ol = res["open_loop"]
    assert ol["sent"] == 10 * 24 and ol["stored"] == ol["codes"].get(201, 0) > 0
    assert sum(r["n"] for r in ol["timeline"]) == ol["sent"]  # every upload in one window of the timeline
    assert ol["server_cpu_ms_per_upload"] > 0
    with Image.open(tmp_path / "service_latency.png") as im:
        assert im.size[0] > 400
    assert res["queued_jobs"] > 0  # processing was queued, not run: the figures are the API's
    assert res["max_closed_loop_per_s"] > 0 and res["closed_loop"][0]["codes"].get(201, 0) > 0
    assert res["trajectory_update"]["poses"] == 1000 and res["map_download"]["points"] == 100_000
    assert "| open loop: upload latency p50 |" in markdown(res)
