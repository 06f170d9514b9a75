"""An upload that crashed between its state.json and its meta.json is completed by the retry: the keyframe
is counted and batched exactly once, never lost."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scarf_service.client import keyframe_parts
from scarf_service.compose import build_service
from scarf_service.config import load_settings
from scarf_service.datasets.loader import load_dataset
from scarf_service.errors import ConflictError
from scarf_service.schemas import KeyframeMeta


def _parts(frame):  # type: ignore[no-untyped-def]
    parts = keyframe_parts(frame, jpeg=False)
    return KeyframeMeta.model_validate(json.loads(parts["meta"][1])), parts["image"][1], parts["depth"][1]


def test_retry_after_a_crash_between_state_and_meta(tmp_path: Path) -> None:
    svc = build_service(load_settings(data_dir=tmp_path, redis_url=None, api_keys=None, api_keys_file=None,
                                      embedded_workers=0))
    ds = load_dataset("synthetic:room?frames=8&seed=4")
    m = svc.create_map("default", "crash", {"keyframe_selection": "all", "batch_size": 3})
    for i in range(3):
        meta, img, depth = _parts(ds.frame(i))
        assert svc.add_keyframe("default", m.map_id, ds.frame(i).keyframe_id, meta, img, depth).created
    # what a crash after state.json and before meta.json leaves on disk: the keyframe is counted and batched
    # (the third upload closed the first batch) but has no meta.json
    kf = ds.frame(2).keyframe_id
    (tmp_path / "tenants/default/maps" / m.map_id / "keyframes" / kf / "meta.json").unlink()
    before = svc.status("default", m.map_id)
    meta, img, depth = _parts(ds.frame(2))
    again = svc.add_keyframe("default", m.map_id, kf, meta, img, depth)
    assert not again.created and again.out.selected and again.out.submap_id == "sm-000000"
    after = svc.status("default", m.map_id)
    assert after.keyframes == before.keyframes and after.keyframes.received == 3  # counted once
    assert after.submaps.total == 1
    assert svc.get_keyframe("default", m.map_id, kf).submap_ids == ["sm-000000"]
    # different content under that id is still a conflict
    meta4, img4, depth4 = _parts(ds.frame(3))
    with pytest.raises(ConflictError):
        svc.add_keyframe("default", m.map_id, kf, meta4, img4, depth4)


def test_uploads_see_state_written_by_another_process(tmp_path: Path) -> None:
    """The upload path reuses the state object of its own last write only while state.json holds exactly those
    bytes: a state written by another process (a worker, a second API) in between is read and used."""
    settings = load_settings(data_dir=tmp_path, redis_url=None, api_keys=None, api_keys_file=None,
                             embedded_workers=0)
    api, other = build_service(settings), build_service(settings)  # two processes sharing the data directory
    ds = load_dataset("synthetic:room?frames=6&seed=5")
    m = api.create_map("default", "shared", {"keyframe_selection": "all", "batch_size": 3})
    for i in range(2):
        meta, img, depth = _parts(ds.frame(i))
        api.add_keyframe("default", m.map_id, ds.frame(i).keyframe_id, meta, img, depth)
    with other.repo.map_lock("default", m.map_id):  # e.g. a job of another process changes the state
        st = other.repo.get_state("default", m.map_id)
        st.last_error = "written by the other process"
        st.map_version += 7
        other.repo.put_state("default", m.map_id, st)
    meta, img, depth = _parts(ds.frame(2))
    api.add_keyframe("default", m.map_id, ds.frame(2).keyframe_id, meta, img, depth)
    after = api.status("default", m.map_id)
    assert after.last_error == "written by the other process" and after.map_version == 7
    assert after.keyframes.received == 3 and after.submaps.total == 1  # and the upload's own changes are there
    # the other process's uploads continue from the API's state in turn
    meta, img, depth = _parts(ds.frame(3))
    other.add_keyframe("default", m.map_id, ds.frame(3).keyframe_id, meta, img, depth)
    assert api.status("default", m.map_id).keyframes.received == 4
