"""`scarf bench quality --size small`: the ablation and chunk-wise tables' structure, plots, sanity (no timings)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from scarf_service.bench.quality import ABLATION_ROWS, SIZES, batch_starts, corrupt_per_batch, load_scene
from scarf_service.cli import build_parser


def test_batch_starts_share_one_frame() -> None:
    assert batch_starts(11, 6) == [0, 5]
    assert batch_starts(12, 6) == [0, 5, 10]
    assert batch_starts(21, 11) == [0, 10]


def test_corruption_is_per_batch_and_seeded() -> None:
    scene = load_scene(SIZES["small"].scenes[0])
    a = corrupt_per_batch(scene.frames, 6, seed=0)
    b = corrupt_per_batch(scene.frames, 6, seed=0)
    assert len(a) == len(scene.frames)
    assert all(np.array_equal(x.depth, y.depth) for x, y in zip(a, b, strict=True))
    for f in a:
        assert f.confidence is not None and f.confidence.shape == f.depth.shape
        valid = f.depth_gt > 0
        ratio = np.median(f.depth[valid] / f.depth_gt[valid])
        assert 0.7 < ratio < 1.4 and not np.allclose(f.depth[valid], f.depth_gt[valid])
    assert scene.gt_frame_index.max() == len(scene.frames) - 1


@pytest.mark.slow
def test_bench_quality_small_writes_tables_and_plots(tmp_path: Path) -> None:
    args = build_parser().parse_args(["bench", "quality", "--size", "small", "--out", str(tmp_path)])
    assert args.func(args) == 0
    res = json.loads((tmp_path / "quality.json").read_text())
    rows = res["ablation"]["B6"]["room"]
    assert set(rows) == set(ABLATION_ROWS)
    for m in rows.values():
        g = m["global"]
        assert math.isfinite(g["error"]) and 0 < g["precision"] <= 1 and 0 < g["recall"] <= 1
        assert m["submaps"] >= 2 and m["failed_submaps"] == 0
    full = rows["full"]
    assert set(full["stage_seconds"]) >= {"matching", "frame_opt", "fusion"}
    assert "matching" not in rows["direct aggregation"]["stage_seconds"]
    chunks = res["chunkwise"]["room"]["uploaded GFM-corrupted"]["chunks"]
    assert len(chunks["chunks"]) >= 1 and math.isfinite(chunks["mean"]["precision"])
    assert "B6" in res["targets"] and "room" in res["targets"]["B6"]["scenes"]
    for name in ("quality_errormap_room.png", "quality_ablation_b6.png", "quality_chunks.png"):
        assert (tmp_path / name).stat().st_size > 10_000, name
    md = (tmp_path / "quality.md").read_text()
    assert "| direct aggregation |" in md and "| full |" in md and "Chunk-wise" in md


def test_eval_metrics_table_lists_every_metric() -> None:
    from scarf_service.eval.cli import metrics_table

    res = {"ate": {"rmse": 0.01, "mean": 0.009, "median": 0.008, "max": 0.03, "with_scale": True, "matched": 30},
           "map": {"threshold": 0.03, "precision": 0.8, "recall": 0.5, "f1": 0.61, "error": 0.02, "completion": 0.04,
                   "n_recon": 100, "n_gt": 200}}
    t = metrics_table(res)
    assert "ATE RMSE (Sim(3), 30 poses) | 0.0100 m" in t and "precision (3 cm) | 80.0 %" in t
    assert "reconstruction error (mean) | 2.00 cm" in t
