"""``scarf eval``: metrics of a map .ply and/or an estimated trajectory against ground truth.

Ground truth (``--gt``) is a dataset source (``synthetic:…``, a 7-Scenes or TUM folder: GT poses, and GT
surface points: the synthetic world's ``gt_surface()`` or, for real data, sensor depth of up to
``GT_MAX_VIEWS`` evenly spread frames back-projected with the GT poses) or a trajectory file (TUM,
EuRoC ``.csv``, 7-Scenes folder of pose files: ATE only).

- ATE: the estimate (TUM) associated to GT by timestamp (``ASSOC_MAX_DT``), SE(3) or Sim(3) (``--sim3``).
- Map: with a trajectory, the map moves with the trajectory's alignment to GT (Sim(3) with ``--sim3``,
  else SE(3)); without one it is assumed to be in the GT frame; then ICP (5 cm) and ``recon_metrics``
  (``--voxel`` on both sides). The map is scored as given: the service's ``map.ply`` and `scarf map`'s output are
  already confidence-filtered (the 25th percentile at assembly); ``--confidence-percentile P`` filters again (for
  an unfiltered cloud). Filtering by default was why the demo report and `scarf eval` disagreed on one map (a
  second 25th-percentile cut: recall 15.1 % vs 9.6 % on a 40-frame room at 160x120; ICP and the GT voxel moved it
  by 0.3 points). ``score_map`` is the computation; `scarf replay` / `scarf demo` write their report's quality
  with ``evaluate`` itself, so the report and ``scarf eval --gt SOURCE --map map.ply --trajectory trajectory.txt``
  give the same numbers.
- Mismatch warnings (``check_match``): a ground truth that is not the sequence the map was made from (a 60-frame
  run scored against the default 178-frame scene samples its path elsewhere) is named: the ``report.json`` next
  to the map (its ``source`` and frame count), the trajectory's poses that match no GT timestamp or a GT of
  another length, a trajectory far from the GT after alignment, a map that hardly overlaps the GT surface.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from scarf_service.errors import InvalidInputError
from scarf_service.eval.ate import associate_by_time, ate
from scarf_service.eval.chunks import evaluate_global
from scarf_service.eval.recon import DEFAULT_THRESHOLD, VOXEL_INDOOR, backproject_frames

ASSOC_MAX_DT = 0.02
GT_MAX_VIEWS = 100
GT_PIXEL_STRIDE = 4


def load_ground_truth(gt: str, with_surface: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``--gt`` -> (timestamps (N,), GT poses (N, 4, 4), GT surface points (M, 3) or None; None too when
    ``with_surface`` is False)."""
    from scarf_service.datasets.base import SequenceDataset
    from scarf_service.datasets.loader import load_dataset
    from scarf_service.io.trajectory import read_trajectory

    base = gt.split("?", 1)[0]
    p = Path(base)
    if p.is_file() or (p.is_dir() and not _is_dataset_folder(p)):
        ts, T = read_trajectory(p)
        return ts, T, None
    ds = load_dataset(gt)
    if not isinstance(ds, SequenceDataset) or ds.poses_gt is None:
        raise InvalidInputError(f"{gt!r} has no ground-truth poses")
    ts, T = np.asarray(ds.timestamps), np.asarray(ds.poses_gt)
    if not with_surface:
        return ts, T, None
    surface = ds.gt_surface()
    if surface is None:
        idx = np.unique(np.linspace(0, len(ds) - 1, min(GT_MAX_VIEWS, len(ds))).round().astype(int))
        frames = [ds.frame(int(i)) for i in idx]
        depths = [f.depth_gt for f in frames if f.depth_gt is not None]
        if len(depths) == len(frames):
            D = np.stack(depths)
            surface, _ = backproject_frames(D, frames[0].camera.K, T[idx], stride=GT_PIXEL_STRIDE)
    return ts, T, None if surface is None else np.asarray(surface, np.float64)


def _is_dataset_folder(p: Path) -> bool:
    from scarf_service.datasets.sevenscenes import is_7scenes_folder
    from scarf_service.datasets.tum import is_tum_folder

    return is_7scenes_folder(p) or is_tum_folder(p)


#: A trajectory whose RMSE after alignment exceeds this share of the GT path length is "not this sequence".
ATE_MISMATCH_SHARE = 0.2
#: A map of which fewer points than this lie within the threshold of the GT surface is "not this scene".
PRECISION_MISMATCH = 0.2


def score_map(points: np.ndarray, confidence: np.ndarray, surface: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray,
              *, threshold: float = DEFAULT_THRESHOLD, voxel: float | None = VOXEL_INDOOR, sim3: bool = False,
              percentile: float | None = None) -> dict:
    """The map metrics of ``scarf eval`` and of the replay report: the map (N, 3) moved by the alignment of the
    estimated poses (K, 4, 4) to their GT (K, 4, 4), with ``percentile`` a confidence filter when the confidences
    (N,) vary (None: the map as given), ICP (5 cm), ``voxel`` on both sides, ``recon_metrics`` at ``threshold``
    (m)."""
    varying = percentile is not None and confidence.size > 0 and float(confidence.max()) > float(confidence.min())
    m, S = evaluate_global(np.asarray(points, np.float64), T_est, T_gt, surface,
                           confidence=confidence if varying else None, percentile=percentile, threshold=threshold,
                           voxel=voxel, with_scale=sim3)
    return {**m.to_dict(), "alignment_scale": S.s, "confidence_filter": percentile if varying else None}


def _path_length(T: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()) if len(T) > 1 else 0.0


def check_match(gt: str, *, n_gt: int, map_ply: str | None, trajectory: dict | None,
                map_metrics: dict | None) -> list[str]:
    """Warnings that the ground truth ``gt`` (``n_gt`` poses) is not what the map or trajectory was made from
    (see the module docstring); empty when nothing points that way."""
    warnings: list[str] = []
    if map_ply is not None:
        report = Path(map_ply).with_name("report.json")
        if report.is_file():
            try:
                made = json.loads(report.read_text())
            except ValueError:
                made = {}
            src = made.get("source")
            frames = (made.get("uploaded") or {}).get("frames")
            if isinstance(src, str) and src.strip() != gt.strip():
                warnings.append(f"{report} says the map was made from {src!r} ({frames} frames), but --gt is "
                                f"{gt!r} ({n_gt} frames): score it with --gt {src!r}")
    other_length = ""
    if trajectory is not None and trajectory["estimated"] != n_gt:
        other_length = (f"; the trajectory has {trajectory['estimated']} poses, the ground truth {n_gt} (a sequence "
                        "with other frame options, e.g. ?frames=N, samples its path differently)")
    if trajectory is not None:
        est, matched = trajectory["estimated"], trajectory["matched"]
        if matched < est:
            warnings.append(f"only {matched} of the {est} poses of the trajectory match a GT timestamp within "
                            f"{ASSOC_MAX_DT} s: the ground truth is another sequence{other_length}")
        if trajectory["path_length"] > 0 and trajectory["rmse"] > ATE_MISMATCH_SHARE * trajectory["path_length"]:
            warnings.append(f"the trajectory is {trajectory['rmse']:.2f} m RMSE from the GT after alignment "
                            f"({100 * trajectory['rmse'] / trajectory['path_length']:.0f} % of the GT path "
                            f"length): not the same sequence{other_length}")
    if map_metrics is not None and map_metrics["precision"] < PRECISION_MISMATCH:
        hint = "" if trajectory is not None else " (no --trajectory: the map is taken to be in the GT frame)"
        warnings.append(f"only {100 * map_metrics['precision']:.1f} % of the map lies within "
                        f"{100 * map_metrics['threshold']:g} cm of the GT surface{hint}: wrong --gt, or the map "
                        f"is of another sequence{other_length}")
    return warnings


def evaluate(gt: str, *, map_ply: str | None = None, trajectory: str | None = None,
             threshold: float = DEFAULT_THRESHOLD, voxel: float | None = VOXEL_INDOOR, sim3: bool = False,
             confidence_percentile: float | None = None) -> dict:
    """The metrics as a JSON-ready dict with ``ate`` and/or ``map`` entries and ``warnings`` (``check_match``)."""
    from scarf_service.io.trajectory import read_trajectory

    if map_ply is None and trajectory is None:
        raise InvalidInputError("scarf eval needs --map and/or --trajectory")
    ts_gt, T_gt, surface = load_ground_truth(gt, with_surface=map_ply is not None)
    out: dict = {"gt": gt}
    T_e = T_g = None
    if trajectory is not None:
        ts_e, T_est = read_trajectory(trajectory)
        ie, ig = associate_by_time(ts_e, ts_gt, ASSOC_MAX_DT)
        if len(ie) < 3:
            raise InvalidInputError(f"only {len(ie)} poses of {trajectory} match GT timestamps within "
                                    f"{ASSOC_MAX_DT} s; need >= 3 (is --gt the sequence the trajectory is of?)")
        T_e, T_g = T_est[ie], T_gt[ig]
        res = ate(T_e, T_g, with_scale=sim3)
        out["ate"] = {**res.to_dict(), "matched": len(ie), "estimated": len(ts_e), "gt_poses": len(ts_gt)}
    if map_ply is not None:
        from scarf_service.io.ply import read_ply

        if surface is None:
            raise InvalidInputError(f"ground truth {gt!r} has no surface (a trajectory file): cannot score a map")
        pts, _, conf = read_ply(map_ply)
        if T_e is None or T_g is None:
            T_e = T_g = T_gt  # map assumed in the GT frame: identity alignment
        out["map"] = score_map(pts, conf, surface, T_e, T_g, threshold=threshold, voxel=voxel, sim3=sim3,
                               percentile=confidence_percentile)
    traj = None if "ate" not in out else {**out["ate"], "path_length": _path_length(T_g if T_g is not None else T_gt)}
    out["warnings"] = check_match(gt, n_gt=len(ts_gt), map_ply=map_ply, trajectory=traj, map_metrics=out.get("map"))
    return out


def metrics_table(result: dict) -> str:
    """The metrics of ``evaluate`` as a small markdown table (ATE in m, map distances in cm, shares in %)."""
    rows = ["| metric | value |", "|---|---|"]
    if "ate" in result:
        a = result["ate"]
        kind = "Sim(3)" if a["with_scale"] else "SE(3)"
        rows += [f"| ATE RMSE ({kind}, {a['matched']} poses) | {a['rmse']:.4f} m |",
                 f"| ATE mean / median / max | {a['mean']:.4f} / {a['median']:.4f} / {a['max']:.4f} m |"]
    if "map" in result:
        m = result["map"]
        rows += [f"| precision ({100 * m['threshold']:g} cm) | {100 * m['precision']:.1f} % |",
                 f"| recall | {100 * m['recall']:.1f} % |", f"| F1 | {100 * m['f1']:.1f} % |",
                 f"| reconstruction error (mean) | {100 * m['error']:.2f} cm |",
                 f"| completion (mean) | {100 * m['completion']:.2f} cm |",
                 f"| points evaluated / GT points | {m['n_recon']} / {m['n_gt']} |"]
    return "\n".join(rows) + "\n"


def run_eval(args: argparse.Namespace) -> int:
    """Entry point of ``scarf eval`` (arguments from ``scarf_service.cli``): the JSON on stdout (and in
    ``--json``), the table on stderr."""
    result = evaluate(args.gt, map_ply=args.map_ply, trajectory=args.trajectory, threshold=args.threshold,
                      voxel=args.voxel if args.voxel and args.voxel > 0 else None, sim3=args.sim3,
                      confidence_percentile=args.confidence_percentile)
    text = json.dumps(result, indent=2)
    if args.json_out:
        Path(args.json_out).write_text(text + "\n")
    sys.stdout.write(text + "\n")
    sys.stderr.write(metrics_table(result))
    for w in result["warnings"]:
        sys.stderr.write(f"scarf eval: WARNING: {w}\n")
    return 0
