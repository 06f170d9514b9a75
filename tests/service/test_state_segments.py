"""The map state on disk: ``state.json`` keeps the most recent submaps and names sealed segment files for the
others (``MapRepository``, storage/repository.py), so that it does not grow with the map. Real files: a round
trip, a data directory of before the segments, a crash between the segments and state.json, readers racing a
writer that replaces segments."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

import pytest

from scarf_service.storage import repository
from scarf_service.storage.local import LocalStorage
from scarf_service.storage.records import MapState, SessionState, SubmapRecord
from scarf_service.storage.repository import SEGMENT_DIR, SEGMENT_SUBMAPS, MapRepository

T, M = "default", "m-segments"


def _state(n: int, version: int = 0) -> MapState:
    st = MapState(keyframes_received=3 * n, next_submap=n, map_version=version,
                  sessions={"robot-00": SessionState(submap_ids=[f"sm-{i:06d}" for i in range(n)])})
    for i in range(n):
        sid = f"sm-{i:06d}"
        st.submaps[sid] = SubmapRecord(submap_id=sid, session="robot-00", keyframe_ids=[f"kf-{i}", f"kf-{i + 1}"],
                                       anchor_keyframe_id=f"kf-{i}", attempts=version)
        st.submap_order.append(sid)
    return st


def _folder(root: Path) -> Path:
    return root / "tenants" / T / "maps" / M


def _full(st: MapState) -> dict[str, object]:
    return st.model_dump(exclude={"submap_segments"})


def test_state_round_trips_and_state_json_holds_only_the_last_submaps(tmp_path: Path) -> None:
    repo = MapRepository(LocalStorage(tmp_path))
    n = 2 * SEGMENT_SUBMAPS + 5
    st = _state(n)
    repo.put_state(T, M, st)
    back = repo.get_state(T, M)
    assert _full(back) == _full(_state(n)) and back.submap_order == st.submap_order
    assert len(back.submap_segments) == 2 and len(list((_folder(tmp_path) / SEGMENT_DIR).iterdir())) == 2
    small = (_folder(tmp_path) / "state.json").stat().st_size
    repo.put_state(T, M, _state(n + 10 * SEGMENT_SUBMAPS))  # ten times the submaps: state.json the same size
    assert (_folder(tmp_path) / "state.json").stat().st_size < 1.5 * small + 2048
    assert len(list((_folder(tmp_path) / SEGMENT_DIR).iterdir())) == 12
    assert _full(repo.get_state(T, M)) == _full(_state(n + 10 * SEGMENT_SUBMAPS))


def test_a_changed_submap_rewrites_its_segment_only_and_the_old_one_goes(tmp_path: Path) -> None:
    repo = MapRepository(LocalStorage(tmp_path))
    repo.put_state(T, M, _state(3 * SEGMENT_SUBMAPS))
    st = repo.get_state(T, M)
    before = list(st.submap_segments)
    st.submaps["sm-000001"].state = "done"  # in the first segment
    repo.put_state(T, M, st)
    after = repo.get_state(T, M)
    assert after.submaps["sm-000001"].state == "done"
    assert after.submap_segments[0] != before[0] and after.submap_segments[1:] == before[1:]
    assert sorted(p.name for p in (_folder(tmp_path) / SEGMENT_DIR).iterdir()) == sorted(after.submap_segments)


def test_a_data_directory_of_before_the_segments_loads_and_is_migrated(tmp_path: Path) -> None:
    """state.json as every version before wrote it (all submaps inline, no segment names) loads as it is; the
    next write of the upload path moves the sealed submaps out."""
    n = 2 * SEGMENT_SUBMAPS + 1
    folder = _folder(tmp_path)
    folder.mkdir(parents=True)
    legacy = _state(n).model_dump(mode="json", exclude={"submap_segments"})
    import json

    (folder / "state.json").write_text(json.dumps(legacy))
    repo = MapRepository(LocalStorage(tmp_path))
    st = repo.get_state_for_update(T, M)
    assert _full(st) == _full(_state(n)) and not st.submap_segments
    repo.commit_keyframes(T, M, [], [], st)
    assert len(repo.get_state(T, M).submap_segments) == 2
    assert _full(MapRepository(LocalStorage(tmp_path)).get_state(T, M)) == _full(_state(n))


def test_a_crash_between_the_segments_and_state_json_leaves_the_old_state(tmp_path: Path) -> None:
    """Segments are written (and made durable) before state.json, under new names: what a crash between the two
    leaves is the old state.json with its old segments, plus segments nothing names, removed by the next write
    that writes a segment."""
    data, crashed = tmp_path / "data", tmp_path / "crashed"
    repo = MapRepository(LocalStorage(data))
    repo.put_state(T, M, _state(2 * SEGMENT_SUBMAPS, version=1))
    shutil.copytree(data, crashed)
    repo.put_state(T, M, _state(2 * SEGMENT_SUBMAPS, version=2))  # every segment changes
    old_head = (_folder(crashed) / "state.json").read_bytes()
    for seg in (_folder(data) / SEGMENT_DIR).iterdir():  # the new segments reached the disk, state.json did not
        shutil.copy(seg, _folder(crashed) / SEGMENT_DIR / seg.name)
    assert (_folder(crashed) / "state.json").read_bytes() == old_head
    again = MapRepository(LocalStorage(crashed))
    st = again.get_state(T, M)
    assert _full(st) == _full(_state(2 * SEGMENT_SUBMAPS, version=1))
    assert len(list((_folder(crashed) / SEGMENT_DIR).iterdir())) == 4
    st.keyframes_received += 1
    st.submaps["sm-000000"].state = "done"
    again.put_state(T, M, st)
    assert sorted(p.name for p in (_folder(crashed) / SEGMENT_DIR).iterdir()) == sorted(st.submap_segments)
    assert again.get_state(T, M).keyframes_received == st.keyframes_received


def test_readers_see_whole_states_while_a_writer_replaces_segments(tmp_path: Path) -> None:
    """Every write changes every submap (``attempts`` = the write's version): a reader gets one version only,
    never a mix, although the writer removes the segments it replaced."""
    repo = MapRepository(LocalStorage(tmp_path))
    n = 3 * SEGMENT_SUBMAPS
    repo.put_state(T, M, _state(n, 0))
    stop = threading.Event()
    seen: list[int] = []
    errors: list[BaseException] = []

    def read() -> None:
        reader = MapRepository(LocalStorage(tmp_path))
        while not stop.is_set():
            try:
                st = reader.get_state(T, M)
                versions = {s.attempts for s in st.submaps.values()}
                assert versions == {st.map_version} and len(st.submaps) == n, versions
                seen.append(st.map_version)
            except BaseException as e:
                errors.append(e)
                return

    threads = [threading.Thread(target=read) for _ in range(2)]
    for t in threads:
        t.start()
    for v in range(1, 40):
        repo.put_state(T, M, _state(n, v))
    stop.set()
    for t in threads:
        t.join(30)
    assert not errors, errors[0]
    assert seen and len(set(seen)) > 1


@pytest.mark.parametrize("size", [4])
def test_the_upload_path_keeps_sealed_segments_it_did_not_change(tmp_path: Path, size: int,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """``commit_keyframes`` (the upload path) writes state.json and, when the tail fills, one new segment; the
    segments already sealed are neither serialized nor written again."""
    monkeypatch.setattr(repository, "SEGMENT_SUBMAPS", size)
    repo = MapRepository(LocalStorage(tmp_path))
    repo.put_state(T, M, MapState())
    names: list[str] = []
    for n in range(1, 4 * size + 2):
        st = repo.get_state_for_update(T, M)
        sid = f"sm-{n:06d}"
        session = f"robot-{n % 3}"
        st.submaps[sid] = SubmapRecord(submap_id=sid, session=session, keyframe_ids=["a"], anchor_keyframe_id="a")
        st.submap_order.append(sid)
        st.sessions.setdefault(session, SessionState()).submap_ids.append(sid)
        repo.commit_keyframes(T, M, [], [], st)
        assert st.submap_segments[:len(names)] == names  # earlier segments kept, by name
        names = list(st.submap_segments)
        assert len(names) == n // size
    fresh = MapRepository(LocalStorage(tmp_path)).get_state(T, M)
    assert fresh.submap_order == [f"sm-{n:06d}" for n in range(1, 4 * size + 2)]
    for k in range(3):
        assert fresh.sessions[f"robot-{k}"].submap_ids == [f"sm-{n:06d}" for n in range(1, 4 * size + 2) if n % 3 == k]
    assert _full(fresh) == _full(repo.get_state_for_update(T, M))


def test_two_processes_take_turns_and_see_each_others_changes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two repositories on one data directory (two API processes) add submaps in turns through the upload path,
    and a job changes a sealed submap in between: each sees every change of the other, and a fresh reader
    the same state as both."""
    monkeypatch.setattr(repository, "SEGMENT_SUBMAPS", 3)
    a, b = MapRepository(LocalStorage(tmp_path)), MapRepository(LocalStorage(tmp_path))
    a.put_state(T, M, MapState())
    for n in range(40):
        repo = (a, b)[n % 2 if n < 20 else (n // 3) % 2]
        st = repo.get_state_for_update(T, M)
        assert len(st.submaps) == n and st.submap_order == [f"sm-{i:06d}" for i in range(n)]
        if n == 25:
            assert st.submaps["sm-000001"].state == "done"  # the job's change, seen by the upload path
        sid, session = f"sm-{n:06d}", f"robot-{n % 2}"
        st.submaps[sid] = SubmapRecord(submap_id=sid, session=session, keyframe_ids=["k"], anchor_keyframe_id="k")
        st.submap_order.append(sid)
        st.sessions.setdefault(session, SessionState()).submap_ids.append(sid)
        st.keyframes_received += 1
        repo.commit_keyframes(T, M, [], [], st)
        if n == 20:  # a job (another reader) changes a submap of the first segment
            job = MapRepository(LocalStorage(tmp_path))
            js = job.get_state(T, M)
            js.submaps["sm-000001"].state = "done"
            job.put_state(T, M, js)
    fresh = MapRepository(LocalStorage(tmp_path)).get_state(T, M)
    assert fresh.keyframes_received == 40 and fresh.submaps["sm-000001"].state == "done"
    for k in range(2):
        assert fresh.sessions[f"robot-{k}"].submap_ids == [f"sm-{i:06d}" for i in range(40) if i % 2 == k]
    assert _full(a.get_state_for_update(T, M)) == _full(fresh) == _full(b.get_state_for_update(T, M))
