"""Features once per keyframe through the job code: the overlap frame, the rebuilds after a trajectory update
and a loop edge use the features the first build extracted (in memory, or stored next to the keyframe), and a
build without them gives the same submap."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from scarf_service.client import keyframe_parts
from scarf_service.compose import Components, embedded
from scarf_service.config import load_settings
from scarf_service.datasets.loader import load_dataset
from scarf_service.engine.config import MapConfig
from scarf_service.geometry.se3 import pose_to_quat_t
from scarf_service.schemas import KeyframeMeta, LoopClosure, TrajectoryPose, TrajectoryUpdate
from scarf_service.storage.repository import FEATURES_PREFIX

pytestmark = pytest.mark.slow  # an 11-frame map, its rebuilds and two more builds: ~20 s

CONFIG = {"processing_resolution": 252, "keyframe_selection": "all", "batch_size": 6}
T = "default"


@pytest.fixture
def app(tmp_path: Path) -> Iterator[Components]:
    with embedded(load_settings(data_dir=tmp_path / "data", redis_url=None, api_keys=None,
                                api_keys_file=None)) as parts:
        yield parts


def _features_of(app: Components, map_id: str) -> list[dict]:
    return [s.diagnostics.get("features") or {} for s in app.service.submaps(T, map_id)]


def test_features_are_extracted_once_per_keyframe(app: Components) -> None:
    ds = load_dataset("synthetic:room?frames=11&seed=1&depth=gt")
    frames = [ds.frame(i) for i in range(11)]
    svc, runner = app.service, app.runner
    map_id = svc.create_map(T, "features", CONFIG).map_id
    for f in frames:
        parts = keyframe_parts(f, jpeg=False)
        meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
        svc.add_keyframe(T, map_id, f.keyframe_id, meta, parts["image"][1], parts["depth"][1])
    svc.flush(T, map_id)
    assert svc.queue.join(timeout=600)
    # two batches sharing one frame: 11 extractions for 12 frame slots
    assert _features_of(app, map_id) == [{"extracted": 6, "reused": 0}, {"extracted": 5, "reused": 1}]
    assert runner.features.stats.saved == 11
    kf_dir = f"{svc.repo.map_prefix(T, map_id)}/keyframes/{frames[0].keyframe_id}"
    assert any(n.startswith(FEATURES_PREFIX) for n in svc.repo.storage.list(kf_dir))

    # a fresh process's memory: a trajectory update that moves frames within both batches, with a loop closure
    # between them, rebuilds both submaps and links them from the stored features alone
    runner.features.clear()
    before = dataclasses.replace(runner.features.stats)
    moved = []
    for k in (2, 8):
        Tk = frames[k].T_world_cam.copy()
        Tk[:3, 3] += [0.02, 0.0, 0.01]
        q, t = pose_to_quat_t(Tk)
        moved.append(TrajectoryPose(keyframe_id=frames[k].keyframe_id, position=t.tolist(),
                                    orientation_xyzw=q.tolist()))
    loop = LoopClosure(a=frames[1].keyframe_id, b=frames[9].keyframe_id)
    svc.update_trajectory(T, map_id, TrajectoryUpdate(poses=moved, loop_closures=[loop]))
    assert svc.queue.join(timeout=600)
    records = svc.submaps(T, map_id)
    assert [r.version for r in records] == [2, 2]
    assert _features_of(app, map_id) == [{"extracted": 0, "reused": 6}] * 2
    stats = runner.features.stats
    assert (stats.saved, stats.misses) == (before.saved, before.misses)  # nothing extracted again
    assert stats.stored_hits == before.stored_hits + 11  # (the loop edge's two frames: from memory by then)

    # the same rebuild without any stored or remembered features: the same submap
    state = svc.repo.get_state(T, map_id)
    config = MapConfig(**CONFIG)
    srec = state.submaps[records[0].submap_id]
    previous = runner.reader.submap(T, map_id, srec.submap_id, srec.version)
    cached = runner._build_submap(T, map_id, srec, config, previous)
    assert cached.diagnostics["matching"]["features"] == {"extracted": 0, "reused": 6}
    runner.features.clear()
    for f in frames:
        d = f"{svc.repo.map_prefix(T, map_id)}/keyframes/{f.keyframe_id}"
        for name in svc.repo.storage.list(d):
            if name.startswith(FEATURES_PREFIX):
                svc.repo.storage.delete_prefix(f"{d}/{name}")
    fresh = runner._build_submap(T, map_id, srec, config, previous)
    assert fresh.diagnostics["matching"]["features"] == {"extracted": 6, "reused": 0}
    for name in ("points", "colors", "confidence", "pixel_index", "frame_scales"):
        np.testing.assert_array_equal(getattr(cached, name), getattr(fresh, name), err_msg=name)
