"""The engine's ``Submap`` as stored: named arrays (compact dtypes) plus JSON metadata in the repository."""

from __future__ import annotations

from typing import Any

import numpy as np

from scarf_service.engine.types import Submap
from scarf_service.storage.repository import MapRepository


def submap_arrays(sm: Submap) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``sm`` as (arrays, metadata): points float32, colors uint8, confidences and depth float16."""
    arrays: dict[str, np.ndarray] = {
        "points": sm.points.astype(np.float32), "colors": sm.colors.astype(np.uint8),
        "confidence": sm.confidence.astype(np.float16), "pixel_index": sm.pixel_index.astype(np.int32),
        "depth": sm.depth.astype(np.float16), "depth_confidence": sm.depth_confidence.astype(np.float16),
        "K": sm.K, "T_world_cam": sm.T_world_cam, "T_world_anchor": sm.T_world_anchor,
        "frame_scales": sm.frame_scales}
    meta: dict[str, Any] = {
        "submap_id": sm.submap_id, "keyframe_ids": sm.keyframe_ids, "anchor_keyframe_id": sm.anchor_keyframe_id,
        "scale": sm.scale, "session": sm.session, "timings": sm.timings, "diagnostics": sm.diagnostics}
    return arrays, meta


def submap_from_arrays(z: dict[str, np.ndarray], meta: dict[str, Any]) -> Submap:
    """Inverse of ``submap_arrays`` (confidences and depth back to float32)."""
    return Submap(
        submap_id=meta["submap_id"], keyframe_ids=meta["keyframe_ids"],
        anchor_keyframe_id=meta["anchor_keyframe_id"], T_world_anchor=z["T_world_anchor"],
        points=z["points"], colors=z["colors"], confidence=z["confidence"].astype(np.float32),
        pixel_index=z["pixel_index"], depth=z["depth"].astype(np.float32),
        depth_confidence=z["depth_confidence"].astype(np.float32), K=z["K"], T_world_cam=z["T_world_cam"],
        frame_scales=z["frame_scales"], scale=float(meta["scale"]), session=meta["session"],
        timings=meta["timings"], diagnostics=meta["diagnostics"],
    )


def put_submap(repo: MapRepository, tenant: str, map_id: str, sm: Submap) -> None:
    """Store ``sm`` (``submaps/{sid}.npz``)."""
    arrays, meta = submap_arrays(sm)
    repo.put_submap(tenant, map_id, sm.submap_id, arrays, meta)


def get_submap(repo: MapRepository, tenant: str, map_id: str, submap_id: str) -> Submap:
    """The stored submap (NotFoundError when it has no data yet)."""
    return submap_from_arrays(*repo.get_submap(tenant, map_id, submap_id))
