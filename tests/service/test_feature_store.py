"""The stored keyframe features (jobs.features over storage.repository): exact round trip, memory before storage,
and never the features of another image (a replaced keyframe, another signature)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from scarf_service.engine.matching.base import Features
from scarf_service.errors import StorageError
from scarf_service.jobs.features import KeyframeFeatures
from scarf_service.storage.local import LocalStorage
from scarf_service.storage.records import CameraRecord, KeyframeRecord, MapRecord
from scarf_service.storage.repository import FEATURES_PREFIX, MapRepository

T, M, KF = "default", "m-000000000001", "kf-0"
SIG = "v1|sift|n2000|504x378"


def _record(content: str) -> KeyframeRecord:
    cam = CameraRecord(model="pinhole", width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    return KeyframeRecord(keyframe_id=KF, timestamp=0.0, camera=cam, position=[0.0, 0.0, 0.0],
                          orientation_xyzw=[0.0, 0.0, 0.0, 1.0], image_ext="png", content_hash=content,
                          received_at=time.time())


@pytest.fixture
def repo(tmp_path: Path) -> MapRepository:
    r = MapRepository(LocalStorage(tmp_path))
    r.put_map(MapRecord(map_id=M, tenant=T, created_at=time.time()))
    r.put_keyframe_blobs(T, M, KF, {"image.png": b"a"})
    r.put_keyframe(T, M, _record("hash-a"))
    return r


def _features(seed: int = 0) -> Features:
    rng = np.random.default_rng(seed)
    d = rng.random((40, 128), dtype=np.float32)
    return Features(rng.random((40, 2), dtype=np.float32) * 60, d / np.linalg.norm(d, axis=1, keepdims=True))


def test_stored_features_round_trip_exactly_and_memory_comes_first(repo: MapRepository) -> None:
    store = KeyframeFeatures(repo)
    f = _features()
    assert store.load(T, M, [KF], SIG) == {}
    store.save(T, M, {KF: f}, SIG)
    assert store.load(T, M, [KF], SIG)[KF] is f  # from memory
    assert (store.stats.memory_hits, store.stats.saved) == (1, 1)
    store.clear()
    got = KeyframeFeatures(repo).load(T, M, [KF], SIG)[KF]  # another process: from the stored blob
    np.testing.assert_array_equal(got.keypoints, f.keypoints)
    np.testing.assert_array_equal(got.descriptors, f.descriptors)
    assert got.descriptors.dtype == np.float32
    assert KeyframeFeatures(repo).load(T, M, [KF], SIG + "|other") == {}  # another signature: none


def test_a_replaced_keyframe_never_gets_the_old_images_features(repo: MapRepository) -> None:
    store = KeyframeFeatures(repo)
    store.save(T, M, {KF: _features()}, SIG)
    kf_dir = f"{repo.map_prefix(T, M)}/keyframes/{KF}"
    assert any(n.startswith(FEATURES_PREFIX) for n in repo.storage.list(kf_dir))
    old, new = _record("hash-a"), _record("hash-b")
    repo.replace_keyframe(T, M, old, new, {"image.png": b"b"})
    assert not any(n.startswith(FEATURES_PREFIX) for n in repo.storage.list(kf_dir))
    assert store.load(T, M, [KF], SIG) == {}  # the memory entry names the old content hash
    # a blob left by a crash between the two writes is refused by its content hash
    store.save(T, M, {KF: _features(1)}, SIG)
    repo.put_keyframe(T, M, _record("hash-c"))
    assert KeyframeFeatures(repo).load(T, M, [KF], SIG) == {}


def test_a_failed_write_does_not_fail_the_job(repo: MapRepository, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(*args: object) -> None:
        raise StorageError("no space left on device")

    store = KeyframeFeatures(repo)
    monkeypatch.setattr(repo, "put_keyframe_features", full)
    f = _features()
    store.save(T, M, {KF: f}, SIG)  # logged, not raised
    assert store.stats.saved == 0 and store.load(T, M, [KF], SIG)[KF] is f  # still in memory
