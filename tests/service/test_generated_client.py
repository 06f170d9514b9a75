"""A client generated from api/openapi.json by openapi-python-client maps a small sequence against a live server:
create a map, upload keyframes (multipart), flush, status, a trajectory update with a loop closure, the
trajectory, submaps, map.ply and a submap's points.ply (GET and HEAD), and problem+json errors parsed into the
generated Problem model."""

from __future__ import annotations

import importlib
import io
import json
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import attrs
import pytest

from scarf_service.client import keyframe_parts
from scarf_service.datasets.loader import load_dataset
from scarf_service.geometry.se3 import pose_to_quat_t
from tests.service.api_support import SMALL_MAP

API = Path(__file__).resolve().parents[2] / "api" / "openapi.json"
PACKAGE = "scarf_api_client"
GENERATOR = Path(sys.executable).with_name("openapi-python-client")
#: The one thing the generator cannot express: a text/plain request body (PUT /trajectory also takes TUM lines).
EXPECTED_WARNINGS = {"PUT /v1/maps/{map_id}/trajectory": "Unsupported content type text/plain"}


@pytest.fixture
def generated(tmp_path: Path) -> Iterator[ModuleType]:
    """The client package generated from the committed contract into ``tmp_path`` and imported."""
    config = tmp_path / "generator.yaml"
    config.write_text(f"project_name_override: scarf-api-client\npackage_name_override: {PACKAGE}\n"
                      "post_hooks: []\n")  # no formatter run: nothing from outside the generator itself
    out = tmp_path / PACKAGE
    proc = subprocess.run([str(GENERATOR), "generate", "--path", str(API), "--config", str(config), "--meta", "none",
                           "--output-path", str(out)], capture_output=True, text=True, timeout=120, check=False)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    assert "Could not find reference" not in log, log
    warnings = dict(re.findall(r"WARNING parsing (\S+ \S+) within \w+\.\s*\n\s*\n?(.+)", log))
    assert warnings == EXPECTED_WARNINGS, log
    sys.path.insert(0, str(tmp_path))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(tmp_path))
        for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
            del sys.modules[name]


def api(name: str) -> Any:
    """``maps.create_map`` -> the generated module ``scarf_api_client.api.maps.create_map``."""
    return importlib.import_module(f"{PACKAGE}.api.{name}")


def wait_idle(get_map: Any, client: Any, map_id: str, status_cls: type, timeout: float = 240) -> Any:
    t_end = time.monotonic() + timeout
    while True:
        st = get_map.sync(map_id, client=client)
        assert isinstance(st, status_cls), st
        if st.idle:
            return st
        assert time.monotonic() < t_end, st.to_dict()
        time.sleep(0.2)


@pytest.mark.slow  # a mapping run (and the generator, about 2 s)
def test_generated_client_maps_a_sequence(generated: ModuleType, live_server_factory) -> None:  # type: ignore[no-untyped-def]
    models = importlib.import_module(f"{PACKAGE}.models")
    types = importlib.import_module(f"{PACKAGE}.types")
    srv = live_server_factory(api_keys="fleet:k-123")
    client = generated.AuthenticatedClient(base_url=srv.url, token="k-123", timeout=60.0)
    create_map, get_map, flush_map = api("maps.create_map"), api("maps.get_map"), api("maps.flush_map")
    put_keyframe = api("keyframes.put_keyframe")

    # 401 without the key, parsed into Problem
    anon = generated.Client(base_url=srv.url, timeout=60.0)
    unauthorized = api("maps.list_maps").sync(client=anon)
    assert isinstance(unauthorized, models.Problem) and unauthorized.status == 401

    # a map with a MapConfig built from the generated model (its enums included)
    config = models.MapConfig.from_dict(SMALL_MAP)
    assert config.keyframe_selection == models.MapConfigKeyframeSelection.ALL
    created = create_map.sync_detailed(client=client, body=models.MapCreate(name="generated", config=config))
    assert created.status_code == 201 and isinstance(created.parsed, models.MapStatus)
    assert created.headers["location"] == f"/v1/maps/{created.parsed.map_id}"
    map_id = created.parsed.map_id
    assert created.parsed.config["batch_size"] == 4 and created.parsed.config["tau_t"] == 0.2

    # keyframes as multipart: meta (the KeyframeMeta JSON), image, depth
    ds = load_dataset("synthetic:room?frames=30&seed=1")
    frames = [ds.frame(i) for i in range(9)]
    # the meta part: a string of JSON, or the KeyframeMeta model where the contract gives the part that schema
    as_model = "KeyframeMeta" in str(attrs.fields(models.PutKeyframeBody).meta.type)

    def meta_part(meta: dict[str, Any]) -> Any:
        return models.KeyframeMeta.from_dict(meta) if as_model else json.dumps(meta)

    for f in frames:
        parts = keyframe_parts(f)
        body = models.PutKeyframeBody(
            meta=meta_part(json.loads(parts["meta"][1])),
            image=types.File(payload=io.BytesIO(parts["image"][1]), file_name="image.jpg", mime_type="image/jpeg"),
            depth=types.File(payload=io.BytesIO(parts["depth"][1]), file_name="depth.png", mime_type="image/png"))
        r = put_keyframe.sync_detailed(map_id, f.keyframe_id, client=client, body=body)
        assert r.status_code == 201, r.content[:300]
        assert isinstance(r.parsed, models.KeyframeOut) and r.parsed.keyframe_id == f.keyframe_id
        assert r.parsed.selected
    again = put_keyframe.sync_detailed(map_id, frames[0].keyframe_id, client=client, body=body)
    assert again.status_code == 409 and isinstance(again.parsed, models.Problem)  # other content, same id
    assert "already exists" in (again.parsed.detail or "")
    bad = models.PutKeyframeBody(meta=meta_part({**json.loads(parts["meta"][1]), "timestamp": -1.0}),
                                 image=types.File(payload=io.BytesIO(parts["image"][1])))
    unprocessable = put_keyframe.sync(map_id, "kf-bad", client=client, body=bad)
    assert isinstance(unprocessable, models.Problem) and unprocessable.status == 422
    assert "meta.timestamp" in (unprocessable.detail or "")

    flushed = flush_map.sync(map_id, client=client)
    assert isinstance(flushed, models.FlushAccepted) and flushed.submap_ids == ["sm-000002"]
    st = wait_idle(get_map, client, map_id, models.MapStatus)
    assert st.keyframes.received == 9 and st.submaps.done == 3 and st.submaps.failed == 0
    version_before = st.map_version

    # the downloads: map.ply and a submap's points.ply, GET and HEAD
    get_map_ply, head_map_ply = api("submaps.get_map_ply"), api("submaps.head_map_ply")
    ply = get_map_ply.sync_detailed(map_id, client=client)
    assert ply.status_code == 200 and ply.content.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert isinstance(ply.parsed, types.File) and ply.parsed.payload.read() == ply.content
    head = head_map_ply.sync_detailed(map_id, client=client)
    assert head.status_code == 200 and head.content == b""
    assert head.headers["etag"] == ply.headers["etag"]
    assert int(head.headers["content-length"]) == len(ply.content)
    assert get_map_ply.sync_detailed(map_id, client=client, if_none_match=ply.headers["etag"]).status_code == 304
    part = get_map_ply.sync_detailed(map_id, client=client, range_="bytes=0-99")
    assert part.status_code == 206 and part.content == ply.content[:100]
    subs = api("submaps.list_submaps").sync(map_id, client=client)
    assert [s.submap_id for s in subs] == ["sm-000000", "sm-000001", "sm-000002"]
    assert all(s.state == models.SubmapOutState.DONE and s.point_count > 0 for s in subs)
    sm = api("submaps.get_submap_ply").sync_detailed(map_id, "sm-000000", client=client)
    sm_head = api("submaps.head_submap_ply").sync_detailed(map_id, "sm-000000", client=client)
    assert sm.status_code == sm_head.status_code == 200 and sm_head.content == b""
    assert int(sm_head.headers["content-length"]) == len(sm.content) and sm_head.headers["etag"] == sm.headers["etag"]

    # a trajectory update (one corrected pose, one loop closure), then the trajectory
    q, t = pose_to_quat_t(frames[4].T_world_cam)
    moved = [float(t[0]) + 0.01, float(t[1]), float(t[2])]
    update = models.TrajectoryUpdate(
        poses=[models.TrajectoryPose(keyframe_id=frames[4].keyframe_id, position=moved,
                                     orientation_xyzw=[float(x) for x in q])],
        loop_closures=[models.LoopClosure(a=frames[0].keyframe_id, b=frames[8].keyframe_id)])
    accepted = api("trajectory.update_trajectory").sync(map_id, client=client, body=update)
    assert isinstance(accepted, models.TrajectoryAccepted) and accepted.trajectory_version == 1
    unknown = models.TrajectoryUpdate(loop_closures=[models.LoopClosure(a="kf-nope", b=frames[0].keyframe_id)])
    refused = api("trajectory.update_trajectory").sync(map_id, client=client, body=unknown)
    assert isinstance(refused, models.Problem) and refused.status == 422 and "kf-nope" in (refused.detail or "")
    st = wait_idle(get_map, client, map_id, models.MapStatus)
    assert st.trajectory_version == 1 and st.map_version > version_before
    traj = api("trajectory.get_trajectory").sync(map_id, client=client)
    assert isinstance(traj, models.Trajectory) and traj.trajectory_version == 1 and len(traj.poses) == 9
    pose = next(p for p in traj.poses if p.keyframe_id == frames[4].keyframe_id)
    assert pose.position == pytest.approx(moved, abs=1e-6)
    newer = head_map_ply.sync_detailed(map_id, client=client)
    assert newer.status_code == 200 and newer.headers["etag"] != ply.headers["etag"]

    # errors of other operations, parsed into Problem
    missing = get_map.sync("m-000000000000", client=client)
    assert isinstance(missing, models.Problem) and missing.status == 404 and missing.title == "Not Found"
    assert missing.instance == "/v1/maps/m-000000000000" and "m-000000000000" in (missing.detail or "")
    invalid = create_map.sync(client=client, body=models.MapCreate(config=models.MapConfig(batch_size=1)))
    assert isinstance(invalid, models.Problem) and invalid.status == 422
    assert "config.batch_size" in (invalid.detail or "")
    no_submap = api("submaps.get_submap_ply").sync(map_id, "sm-999999", client=client)
    assert isinstance(no_submap, models.Problem) and no_submap.status == 404
    assert head_map_ply.sync_detailed("m-000000000000", client=client).status_code == 404
    gone = api("maps.delete_map").sync_detailed(map_id, client=client)
    assert gone.status_code == 204
    assert isinstance(get_map.sync(map_id, client=client), models.Problem)
