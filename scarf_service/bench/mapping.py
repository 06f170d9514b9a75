"""Map a list of frames through the service's own job code (embedded queue, a data directory), uploading
depth *and* confidence, and collect what the benchmarks evaluate: every submap's points in the world
frame with the index (into the uploaded frames) of its anchor keyframe, per-stage timings, scales.

This is ``offline.run_offline`` with two differences the quality benchmark needs: frames come from the
caller (e.g. with depth corrupted by the GFM simulator per batch), and a per-frame confidence map is
uploaded with the depth (float32 ``.npy`` part), as a GFM client would send it.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scarf_service.client import keyframe_parts
from scarf_service.config import load_settings
from scarf_service.datasets.base import FrameRecord
from scarf_service.http.app import build_service, instrumented
from scarf_service.io.ply import read_ply
from scarf_service.schemas import KeyframeMeta

TENANT = "default"


@dataclass
class MapRun:
    """One mapped sequence. points (P, 3) float64 world frame, colors (P, 3) uint8, confidence (P,),
    frame_index (P,) int64 (anchor keyframe of the point's submap, index into the uploaded frames),
    submaps: the service's submap records (dicts), seconds: wall time of the whole run."""

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray
    frame_index: np.ndarray
    submaps: list[dict]
    seconds: float
    failed: int = 0
    extra: dict = field(default_factory=dict)

    def stage_seconds(self) -> dict[str, float]:
        """Mean seconds per submap of every timed stage (done submaps only)."""
        acc: dict[str, list[float]] = {}
        for s in self.submaps:
            for k, v in (s.get("timings") or {}).items():
                acc.setdefault(k, []).append(float(v))
        return {k: float(np.mean(v)) for k, v in acc.items()}


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, np.float32))
    return buf.getvalue()


def map_frames(frames: list[FrameRecord], work: Path, config: dict, *, name: str = "bench") -> MapRun:
    """Upload ``frames`` in order (JPEG image; depth in metres and confidence as float32 .npy),
    flush, wait for every job, and read the submaps back. ``work``: a fresh folder for the data dir."""
    work.mkdir(parents=True, exist_ok=True)
    settings = load_settings(data_dir=work / "data", redis_url=None, api_keys=None, api_keys_file=None)
    svc = build_service(settings)
    svc.queue.start(instrumented(svc.runner), svc.runner.on_failure)
    t0 = time.perf_counter()
    index = {f.keyframe_id: k for k, f in enumerate(frames)}
    try:
        rec = svc.create_map(TENANT, name, config)
        for f in frames:
            parts = keyframe_parts(f, jpeg=True, with_depth=False)
            meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
            depth = _npy(f.depth) if f.depth is not None else None
            conf = _npy(f.confidence) if depth is not None and f.confidence is not None else None
            svc.add_keyframe(TENANT, rec.map_id, f.keyframe_id, meta, parts["image"][1], depth, conf)
        svc.flush(TENANT, rec.map_id)
        svc.queue.join(timeout=3600)  # type: ignore[attr-defined]
        subs = [s.model_dump() for s in svc.submaps(TENANT, rec.map_id)]
        pts, cols, confs, fids = [], [], [], []
        for s in subs:
            if s["state"] != "done":
                continue
            p, c, w = read_ply(svc.submap_ply(TENANT, rec.map_id, s["submap_id"]))
            pts.append(p.astype(np.float64))
            cols.append(c)
            confs.append(w)
            fids.append(np.full(len(p), index[s["anchor_keyframe_id"]], np.int64))
        seconds = time.perf_counter() - t0
    finally:
        svc.queue.stop()
    done = [s for s in subs if s["state"] == "done"]
    if not pts:
        return MapRun(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), np.zeros(0, np.int64),
                      done, seconds, failed=len(subs))
    return MapRun(np.concatenate(pts), np.concatenate(cols), np.concatenate(confs), np.concatenate(fids), done,
                  seconds, failed=len(subs) - len(done))
