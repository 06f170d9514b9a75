"""The map status shows what is queued and running for the map (embedded queue)."""

from __future__ import annotations

import json
from pathlib import Path

from scarf_service.client import keyframe_parts
from scarf_service.compose import build, start_workers
from scarf_service.config import load_settings
from scarf_service.datasets.loader import load_dataset
from scarf_service.schemas import KeyframeMeta


def test_status_lists_queued_jobs_then_goes_idle(tmp_path: Path) -> None:
    app = build(load_settings(data_dir=tmp_path, redis_url=None, api_keys=None, api_keys_file=None))
    svc = app.service
    ds = load_dataset("synthetic:room?frames=6&seed=5")
    m = svc.create_map("default", "jobs", {"keyframe_selection": "all", "batch_size": 3,
                                           "processing_resolution": 168})
    for i in range(3):
        f = ds.frame(i)
        parts = keyframe_parts(f, jpeg=False)
        meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
        svc.add_keyframe("default", m.map_id, f.keyframe_id, meta, parts["image"][1], parts["depth"][1])
    st = svc.status("default", m.map_id)  # no worker is consuming yet
    assert st.jobs.queued == {"depth": 1} and st.jobs.running == {} and not st.idle
    other = svc.create_map("default", "other", {})
    assert svc.status("default", other.map_id).jobs.queued == {}  # per map
    start_workers(app, counted=False)
    try:
        assert svc.queue.join(timeout=120)
        st = svc.status("default", m.map_id)
        assert st.idle and st.jobs.queued == {} and st.jobs.running == {} and st.submaps.done == 1
    finally:
        svc.queue.stop()
