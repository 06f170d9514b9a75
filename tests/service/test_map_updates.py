"""Map-level behaviour through the job code (issue 5): trajectory updates with loop closures, sessions
merged into one world frame, repeated and out-of-order updates."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from scarf_service.client import keyframe_parts
from scarf_service.compose import embedded
from scarf_service.config import load_settings
from scarf_service.datasets.loader import load_dataset
from scarf_service.errors import InvalidInputError
from scarf_service.geometry.se3 import make_pose, pose_to_quat_t
from scarf_service.io.ply import read_ply
from scarf_service.jobs.service import MapService
from scarf_service.schemas import KeyframeMeta, LoopClosure, TrajectoryPose, TrajectoryUpdate

pytestmark = pytest.mark.slow  # minutes: three 60-frame maps through the service

# Synthetic GFM depth has independent per-frame scale errors and the poses' baselines are exact, so the
# metric translations fix each frame's absolute scale; the anchored default (for real sensor depth, where
# cm baselines cannot) keeps the anchor frame's simulated error. Measured on the drifted room: 14 % worse
# than true poses with the anchor, 6 % without it; 0.0289 vs 0.0286 m with true poses.
CONFIG = {"processing_resolution": 252, "keyframe_selection": "all", "batch_size": 6, "frame_scale_anchor": False}
N = 60
LOOPS = [(0, 58), (1, 59)]


@pytest.fixture
def service(tmp_path: Path) -> Iterator[MapService]:
    with embedded(load_settings(data_dir=tmp_path / "data", redis_url=None, api_keys=None,
                                api_keys_file=None)) as app:
        yield app.service


@pytest.fixture(scope="module")
def dataset():  # type: ignore[no-untyped-def]
    return load_dataset(f"synthetic:room?frames={N}&seed=3&drift=0.03&depth=gfm")


@pytest.fixture(scope="module")
def err_truth(dataset, tmp_path_factory: pytest.TempPathFactory) -> float:  # type: ignore[no-untyped-def]
    """Mean distance to the surface (m) of the map built with the true poses: the reference of both tests
    below, mapped once for the module (the same frames, config and engine each time)."""
    data = tmp_path_factory.mktemp("truth") / "data"
    with embedded(load_settings(data_dir=data, redis_url=None, api_keys=None, api_keys_file=None)) as app:
        frames = [dataset.frame(i) for i in range(N)]
        truth = _map(app.service, [dataclasses.replace(f, T_world_cam=f.T_world_cam_gt) for f in frames], "truth")
        return _map_error(app.service, truth, dataset.world)


def _upload(svc: MapService, map_id: str, frame) -> None:  # type: ignore[no-untyped-def]
    import json

    parts = keyframe_parts(frame, jpeg=False)
    meta = KeyframeMeta.model_validate(json.loads(parts["meta"][1]))
    svc.add_keyframe("default", map_id, frame.keyframe_id, meta, parts["image"][1], parts["depth"][1])


def _pose(kf: str, T: np.ndarray) -> TrajectoryPose:
    q, t = pose_to_quat_t(T)
    return TrajectoryPose(keyframe_id=kf, position=t.tolist(), orientation_xyzw=q.tolist())


def _map_error(svc: MapService, map_id: str, world) -> float:  # type: ignore[no-untyped-def]
    assert svc.queue.join(timeout=600)
    key, _ = svc.fused_map("default", map_id, voxel_size=0.02)
    pts, _, _ = read_ply(svc.repo.storage.get_bytes(key))
    assert len(pts) > 1000
    return float(np.mean(world.distance_to_surface(pts)))


def _map(svc: MapService, frames, name: str) -> str:  # type: ignore[no-untyped-def]
    rec = svc.create_map("default", name, CONFIG)
    for f in frames:
        _upload(svc, rec.map_id, f)
    svc.flush("default", rec.map_id)
    return rec.map_id


def test_drifted_map_is_corrected_by_a_trajectory_update(service: MapService, dataset,  # type: ignore
                                                          err_truth: float) -> None:
    frames = [dataset.frame(i) for i in range(N)]
    drifted = _map(service, frames, "drifted")
    err_drifted = _map_error(service, drifted, dataset.world)
    update = TrajectoryUpdate(poses=[_pose(f.keyframe_id, f.T_world_cam_gt) for f in frames],
                              loop_closures=[LoopClosure(a=frames[a].keyframe_id, b=frames[b].keyframe_id)
                                             for a, b in LOOPS])
    version = service.update_trajectory("default", drifted, update)
    assert version == 1
    err_fixed = _map_error(service, drifted, dataset.world)

    assert err_drifted > 1.5 * err_truth  # the drift really hurts the map ...
    assert err_fixed <= 1.10 * err_truth  # ... and the update brings it within 10 % of mapping with true poses
    state = service.repo.get_state("default", drifted)
    # every submap's frames moved relative to each other (drift): each was built again with the corrected poses
    assert all(s.version >= 2 and not s.rebuilding and s.state == "done" for s in state.submaps.values())
    assert [lc.state for lc in state.loop_closures] == ["linked", "linked"], [lc.reason for lc in state.loop_closures]
    # the submaps now follow the corrected anchor poses: the TUM trajectory is the ground truth
    traj = dict((r.keyframe_id, T) for r, T in service.trajectory("default", drifted))
    np.testing.assert_allclose(traj[frames[30].keyframe_id], frames[30].T_world_cam_gt, atol=1e-6)


def test_two_sessions_merged_by_an_update_form_one_map(service: MapService, dataset,  # type: ignore
                                                       err_truth: float) -> None:
    frames = [dataset.frame(i) for i in range(N)]
    c, s = np.cos(0.5), np.sin(0.5)
    G = make_pose(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([1.5, 0.0, -2.0]))  # session b's frame
    a = [dataclasses.replace(f, T_world_cam=f.T_world_cam_gt, session="a") for f in frames[:32]]
    b = [dataclasses.replace(f, T_world_cam=G @ f.T_world_cam_gt, session="b") for f in frames[30:]]
    b = [dataclasses.replace(f, keyframe_id=f"b-{f.keyframe_id}") for f in b]
    map_id = _map(service, a + b, "two sessions")
    err_apart = _map_error(service, map_id, dataset.world)
    status = service.status("default", map_id)
    assert status.submaps.failed == 0
    chains = {s.session for s in service.submaps("default", map_id)}
    assert chains == {"a", "b"}

    # the SLAM back end merged the sessions: session b moves into the common frame, loop pairs join them
    update = TrajectoryUpdate(poses=[_pose(f.keyframe_id, f.T_world_cam_gt) for f in b],
                              loop_closures=[LoopClosure(a=a[0].keyframe_id, b=b[-2].keyframe_id),
                                             LoopClosure(a=a[1].keyframe_id, b=b[-1].keyframe_id)])
    service.update_trajectory("default", map_id, update)
    err_merged = _map_error(service, map_id, dataset.world)

    assert err_apart > 3 * err_truth
    assert err_merged <= 1.10 * err_truth
    state = service.repo.get_state("default", map_id)
    assert any(lc.state == "linked" for lc in state.loop_closures), [lc.reason for lc in state.loop_closures]


def test_repeated_and_out_of_order_updates_are_safe(service: MapService, dataset) -> None:  # type: ignore
    frames = [dataset.frame(i) for i in range(12)]
    map_id = _map(service, frames, "updates")
    kfs = [f.keyframe_id for f in frames]
    shift = make_pose(np.eye(3), np.array([0.0, 0.0, 0.5]))
    u1 = TrajectoryUpdate(poses=[_pose(k, f.T_world_cam_gt) for k, f in zip(kfs, frames, strict=True)])
    u2 = TrajectoryUpdate(poses=[_pose(k, shift @ f.T_world_cam_gt) for k, f in zip(kfs, frames, strict=True)])
    assert service.update_trajectory("default", map_id, u1) == 1
    assert service.update_trajectory("default", map_id, u1) == 1  # a re-send of the latest update: a no-op
    assert service.update_trajectory("default", map_id, u2) == 2
    assert service.update_trajectory("default", map_id, u1) == 3  # an earlier update after another: applied again
    assert service.update_trajectory("default", map_id, u2) == 4
    assert service.update_trajectory("default", map_id, u2) == 4
    assert service.status("default", map_id).trajectory_version == 4
    bad = TrajectoryUpdate(poses=[_pose(kfs[0], frames[0].T_world_cam), _pose("nope", frames[0].T_world_cam)])
    with pytest.raises(InvalidInputError, match="nope"):
        service.update_trajectory("default", map_id, bad)  # all or nothing
    assert service.queue.join(timeout=300)
    traj = dict((r.keyframe_id, T) for r, T in service.trajectory("default", map_id))
    for k, f in zip(kfs, frames, strict=True):
        np.testing.assert_allclose(traj[k], shift @ f.T_world_cam_gt, atol=1e-6)
    assert service.status("default", map_id).submaps.failed == 0
