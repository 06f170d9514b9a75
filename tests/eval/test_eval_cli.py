"""`scarf eval` on a synthetic room: a map and a trajectory that differ from GT by one known Sim(3)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scarf_service.cli import build_parser
from scarf_service.datasets.loader import load_dataset
from scarf_service.errors import InvalidInputError
from scarf_service.eval.cli import evaluate
from scarf_service.io.ply import write_ply
from scarf_service.io.trajectory import write_tum
from scarf_service.sim.drift import axis_angle_rotmat


@pytest.mark.slow  # `scarf eval` in a subprocess
def test_scarf_eval_undoes_a_known_sim3(tmp_path: Path) -> None:
    src = "synthetic:room?frames=30&width=64&height=48"
    ds = load_dataset(src)
    surface = ds.gt_surface().astype(np.float64)
    R = axis_angle_rotmat(np.array([0.2, 1.0, 0.1]), np.array([0.6]))[0]
    s, t = 0.8, np.array([0.5, -1.0, 2.0])
    T = ds.poses_gt.copy()
    T[:, :3, :3] = R @ T[:, :3, :3]
    T[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    write_tum(tmp_path / "est.txt", ds.timestamps, T)
    write_ply(tmp_path / "map.ply", (s * surface @ R.T + t).astype(np.float32))
    args = build_parser().parse_args(["eval", "--gt", src, "--map", str(tmp_path / "map.ply"), "--trajectory",
                                      str(tmp_path / "est.txt"), "--sim3", "--json", str(tmp_path / "m.json")])
    assert args.func(args) == 0
    out = json.loads((tmp_path / "m.json").read_text())
    assert out["ate"]["rmse"] < 1e-6 and out["ate"]["matched"] == 30
    assert out["map"]["precision"] > 0.99 and out["map"]["recall"] > 0.99 and out["map"]["error"] < 0.01
    se3 = evaluate(src, map_ply=str(tmp_path / "map.ply"), trajectory=str(tmp_path / "est.txt"), sim3=False)
    assert se3["ate"]["rmse"] > 0.1 and se3["map"]["precision"] < out["map"]["precision"]
    ate_only = evaluate(str(tmp_path / "est.txt"), trajectory=str(tmp_path / "est.txt"))
    assert ate_only["ate"]["rmse"] < 1e-9
    with pytest.raises(InvalidInputError, match="no surface"):
        evaluate(str(tmp_path / "est.txt"), map_ply=str(tmp_path / "map.ply"))
