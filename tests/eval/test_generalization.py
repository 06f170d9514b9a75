"""``scarf bench generalization`` (issue 12): the small size end to end through ``map_frames``; the per-frame
scale diagnostics; the table structure. No accuracy figure of the mapper is asserted."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from scarf_service.bench.generalization import (
    MAIN_ROWS,
    bench_generalization,
    frame_diagnostics,
    from_runs,
    load_world,
    losses,
    markdown,
)


def test_frame_diagnostics_compare_corrections_to_the_truth() -> None:
    true = np.array([1.10, 0.95, 1.0, 1.02])
    index = {"a": 0, "b": 1, "c": 2, "d": 3}
    records = [
        {"state": "done", "keyframe_ids": ["a", "b", "c"], "scale": 1.0,
         "diagnostics": {"frame_scales": [1 / 1.10, 1 / 0.95, 1.0]}},
        {"state": "done", "keyframe_ids": ["c", "d"], "scale": 2.0, "diagnostics": {"frame_scales": [0.5, 0.5]}},
        {"state": "failed", "keyframe_ids": ["d"], "scale": 1.0, "diagnostics": {}},
    ]
    d = frame_diagnostics(records, true, index)
    assert d["frames"] == 5 and d["uncorrected"] == 1
    assert d["before_worst"] == pytest.approx(math.log(1.10))
    # submap 2: effective corrections 1.0 and 1.0 -> |log 1.0| = 0 and |log 1.02|
    assert d["after_worst"] == pytest.approx(math.log(1.02))
    assert d["after_mean"] == pytest.approx(math.log(1.02) / 5)


def test_world_cache_round_trips(tmp_path: Path) -> None:
    a = load_world("rotation", 2, 3, 64, 48, tmp_path)
    b = load_world("rotation", 2, 3, 64, 48, tmp_path)  # from the cache file
    assert len(list(tmp_path.glob("*.npz"))) == 1
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa.image, fb.image)
        np.testing.assert_array_equal(fa.depth_gt, fb.depth_gt)
        np.testing.assert_array_equal(fa.T_world_cam_gt, fb.T_world_cam_gt)
        assert fa.keyframe_id == fb.keyframe_id and fb.depth is None
    assert a.texture_strength == b.texture_strength and a.voxel == b.voxel


@pytest.mark.slow
def test_small_benchmark_runs_end_to_end(tmp_path: Path) -> None:
    res = bench_generalization("small", tmp_path / "out", jobs=1, cache=tmp_path / "cache")
    kinds, models = res["kinds"], res["models"]
    assert len(res["runs"]) == len(kinds) * len(models) * len(MAIN_ROWS) * res["seeds"]
    for r in res["runs"]:
        u = r["union"]
        assert 0 <= u["precision"] <= 1 and 0 <= u["recall"] <= 1 and math.isfinite(u["error"])
        assert r["submaps"] == 2 and r["failed_submaps"] == 0
        assert r["scales"]["frames"] == 12  # 2 submaps of 6 frames, the overlap frame in both
        assert math.isfinite(r["scales"]["after_mean"]) and r["scales"]["before_mean"] > 0
        if r["row"] == "full":
            assert r["fused"] is not None and 0 <= r["fused"]["precision"] <= 1
    for kind in kinds:
        for model in models:
            for row in MAIN_ROWS:
                a = res["summary"][kind][model][row]["union"]
                assert a["n"] == res["seeds"] and a["precision_worst"] <= a["precision_mean"] + 1e-12
                assert a["error_worst"] >= a["error_mean"] - 1e-12
    text = (tmp_path / "out" / "generalization.md").read_text()
    assert text == markdown(res)
    assert "| kind | model | direct P | full P |" in text and "Per-frame scale" in text
    for kind in kinds:
        assert f"| {kind} | {models[0]} |" in text
    saved = json.loads((tmp_path / "out" / "generalization.json").read_text())
    assert len(saved["runs"]) == len(res["runs"]) and saved["losses"] == losses(res["runs"])
    assert not (tmp_path / "out" / "generalization.partial.jsonl").exists()
    # an interrupted run is summarized from its JSON lines
    lines = tmp_path / "runs.jsonl"
    lines.write_text("".join(json.dumps(r) + "\n" for r in res["runs"]))
    again = from_runs(lines, tmp_path / "again")
    assert again["summary"].keys() == res["summary"].keys()
