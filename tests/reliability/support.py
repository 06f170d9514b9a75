"""Helpers of the reliability suites (no tests here): uploads and polls that ride out a dead or restarting
API, the outcome of one mapping run, and comparisons of two runs."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import open3d as o3d

from scarf_service.client import ApiError, ScarfClient
from scarf_service.datasets.base import FrameRecord

PROBLEM = "application/problem+json"


def retrying(fn: Any, *args: Any, timeout: float = 180.0, **kw: Any) -> Any:
    """Call ``fn`` until it returns: connection errors and 5xx answers (a dead or restarting API, a Redis
    that is down) are retried every 0.2 s; a 4xx is raised at once."""
    t_end = time.monotonic() + timeout
    while True:
        try:
            return fn(*args, **kw)
        except (httpx.TransportError, ApiError) as e:
            if (isinstance(e, ApiError) and e.status_code < 500) or time.monotonic() > t_end:
                raise
            time.sleep(0.2)


def upload_retrying(client: ScarfClient, map_id: str, frame: FrameRecord, timeout: float = 180.0) -> dict[str, Any]:
    out: dict[str, Any] = retrying(client.upload, map_id, frame, timeout=timeout)
    return out


def wait_complete(client: ScarfClient, map_id: str, n_frames: int, timeout: float = 240.0) -> dict[str, Any]:
    """Poll the map's status (riding out a dead API) until idle with every keyframe received and no submap
    pending or processing. Raises TimeoutError with the last status when that does not happen in time."""
    t_end = time.monotonic() + timeout
    st: dict[str, Any] = {}
    while time.monotonic() < t_end:
        try:
            st = client.map_status(map_id)
        except (httpx.TransportError, ApiError):
            time.sleep(0.3)
            continue
        sub = st["submaps"]
        if st["idle"] and st["keyframes"]["received"] == n_frames and sub["pending"] == sub["processing"] == 0:
            return st
        time.sleep(0.3)
    raise TimeoutError(f"map {map_id} not complete after {timeout:.0f} s: {st}")


def read_points(client: ScarfClient, map_id: str, path: Path) -> np.ndarray:
    retrying(client.download_map, map_id, path)
    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


@dataclass
class RunResult:
    """What one mapping run produced: the map's status, its submaps, fused points and trajectory."""

    status: dict[str, Any]
    submaps: list[dict[str, Any]]
    points: np.ndarray
    trajectory: str
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def collect(client: ScarfClient, map_id: str, tmp: Path, status: dict[str, Any], seconds: float) -> RunResult:
    subs: list[dict[str, Any]] = retrying(client.submaps, map_id)
    pts = read_points(client, map_id, tmp / f"{map_id}.ply")
    traj: str = retrying(client.trajectory_tum, map_id)
    return RunResult(status, subs, pts, traj, seconds)


def compare_runs(run: RunResult, ref: RunResult, world: Any) -> list[str]:
    """Differences between ``run`` and the undisturbed ``ref`` beyond tolerance (empty: equal). The same
    submaps with the same keyframes, each within 1 % of the reference's point count and 1e-3 of its scale;
    the fused map within 2 % of the point count and 2 mm of the median distance to the true surface."""
    diffs: list[str] = []
    ids = [s["submap_id"] for s in run.submaps]
    if ids != [s["submap_id"] for s in ref.submaps]:
        return [f"submap ids {ids} != {[s['submap_id'] for s in ref.submaps]}"]
    for a, b in zip(run.submaps, ref.submaps, strict=True):
        if a["keyframe_ids"] != b["keyframe_ids"]:
            diffs.append(f"{a['submap_id']}: keyframes {a['keyframe_ids']} != {b['keyframe_ids']}")
        if abs(a["point_count"] - b["point_count"]) > 0.01 * max(b["point_count"], 1):
            diffs.append(f"{a['submap_id']}: {a['point_count']} points != {b['point_count']}")
        if abs(float(a["scale"]) - float(b["scale"])) > 1e-3:
            diffs.append(f"{a['submap_id']}: scale {a['scale']} != {b['scale']}")
    if abs(len(run.points) - len(ref.points)) > 0.02 * max(len(ref.points), 1):
        diffs.append(f"map: {len(run.points)} points != {len(ref.points)}")
    med_run = float(np.median(world.distance_to_surface(run.points)))
    med_ref = float(np.median(world.distance_to_surface(ref.points)))
    if abs(med_run - med_ref) > 2e-3 or med_run > 0.01:
        diffs.append(f"map: median distance to the surface {med_run:.4f} m != {med_ref:.4f} m")
    return diffs
