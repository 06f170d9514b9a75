"""`scarf eval` names a ground truth that is not the sequence the map was made from."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scarf_service.cli import main
from scarf_service.datasets.loader import load_dataset
from scarf_service.eval.cli import evaluate
from scarf_service.io.ply import write_ply
from scarf_service.io.trajectory import write_tum

RUN = "synthetic:room?frames=20&width=64&height=48"
OTHER = "synthetic:room?frames=60&width=64&height=48"  # the same room, its path sampled by 60 frames


def _outputs(tmp_path: Path) -> tuple[Path, Path]:
    """A replay's outputs for RUN: the true surface as map.ply (confidences vary), the GT poses as trajectory,
    and the report.json that names the source."""
    ds = load_dataset(RUN)
    surface = ds.gt_surface().astype(np.float32)
    conf = np.random.default_rng(0).uniform(1.0, 5.0, len(surface)).astype(np.float32)
    write_ply(tmp_path / "map.ply", surface, confidence=conf)
    write_tum(tmp_path / "trajectory.txt", ds.timestamps, ds.poses_gt)
    (tmp_path / "report.json").write_text(json.dumps({"source": RUN, "uploaded": {"frames": 20}}))
    return tmp_path / "map.ply", tmp_path / "trajectory.txt"


@pytest.mark.slow  # three evaluations of a room
def test_eval_warns_when_the_ground_truth_is_another_sequence(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    ply, traj = _outputs(tmp_path)
    right = evaluate(RUN, map_ply=str(ply), trajectory=str(traj))
    assert right["warnings"] == [] and right["map"]["precision"] > 0.9
    assert right["map"]["confidence_filter"] is None  # the map as given (the service filtered it already)
    cut = evaluate(RUN, map_ply=str(ply), trajectory=str(traj), confidence_percentile=25)
    assert cut["map"]["confidence_filter"] == 25 and cut["map"]["n_recon"] < right["map"]["n_recon"]

    wrong = evaluate(OTHER, map_ply=str(ply), trajectory=str(traj))
    text = " ".join(wrong["warnings"])
    assert f"made from {RUN!r} (20 frames), but --gt is {OTHER!r} (60 frames)" in text
    assert "the trajectory has 20 poses, the ground truth 60" in text and "RMSE from the GT" in text

    # the map alone: the report beside it tells (the surfaces of both samplings of the room coincide)
    code = main(["eval", "--gt", OTHER, "--map", str(ply)])
    err = capsys.readouterr().err
    assert code == 0 and f"scarf eval: WARNING: {tmp_path / 'report.json'} says the map was made from" in err
    # a map far from the GT surface (another scene)
    far = load_dataset(RUN).gt_surface().astype(np.float32) + np.float32(3.0)
    write_ply(tmp_path / "far.ply", far)
    out = evaluate(RUN, map_ply=str(tmp_path / "far.ply"))
    assert any("of the map lies within 3 cm of the GT surface (no --trajectory" in w for w in out["warnings"])
