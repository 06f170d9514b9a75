"""Many robots uploading into ONE map (issue 15; docs/decisions/0002-upload-path.md): concurrent uploads,
committed in groups, give exactly the state of a sequential run with the same per-session order; a SIGKILL of
the API (one, or one of two sharing the data directory with Redis) during a group of concurrent uploads loses
no acknowledged keyframe and counts none twice. Real `scarf serve` processes, real files, no mocks."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from scarf_service.bench.server import start_server, stop_server
from scarf_service.compose import build_service
from scarf_service.config import load_settings
from scarf_service.schemas import KeyframeMeta
from scarf_service.storage.local import LocalStorage
from scarf_service.storage.repository import MapRepository
from tests.conftest import free_port
from tests.service.api_support import jpeg, meta
from tests.service.test_distributed_support import Cluster

CONFIG = {"processing_resolution": 252, "batch_size": 3, "overlap": 1}  # adaptive selection: some refused
SESSIONS, PER_SESSION = 12, 12


def _meta(s: int, i: int) -> dict[str, Any]:
    """Session ``s``'s ``i``-th keyframe: uneven steps along x, so that the selection refuses some."""
    x = 0.15 * i + 0.3 * (i % 4 == 3)
    return meta(i, session=f"robot-{s:02d}", pose={"position": [x, 0.3 * s, 0.0],
                                                   "orientation_xyzw": [0.0, 0.0, 0.0, 1.0]})


def _kf(s: int, i: int) -> str:
    return f"r{s:02d}-{i:03d}"


IMAGES = [jpeg(seed=k) for k in range(4)]


def _image(s: int, i: int) -> bytes:
    return IMAGES[(s + i) % len(IMAGES)]


def fingerprint(data_dir: Path, map_id: str) -> dict[str, Any]:
    """What the upload path decided, read from the files: counts, per-session selection and batching state and
    batches, each keyframe's decision and batches (submap ids depend on the interleaving of sessions: left out);
    every keyframe with meta.json has all its blobs."""
    repo = MapRepository(LocalStorage(data_dir))
    recs = []
    for k in repo.list_keyframes("default", map_id):
        if repo.keyframe_exists("default", map_id, k):
            recs.append(repo.get_keyframe("default", map_id, k))
            assert repo.keyframe_blobs_exist("default", map_id, recs[-1]), k
    st = repo.get_state("default", map_id)  # read last: it names every submap of the records read before it
    kfs = {r.keyframe_id: (r.selected, r.reason, [st.submaps[x].keyframe_ids for x in r.submap_ids]) for r in recs}
    return {"received": st.keyframes_received, "selected": st.keyframes_selected, "submaps": len(st.submaps),
            "sessions": {name: (s.selector, s.batcher, [st.submaps[x].keyframe_ids for x in s.submap_ids])
                         for name, s in st.sessions.items()},
            "keyframes": kfs}


def sequential_reference(tmp: Path) -> dict[str, Any]:
    """The same uploads, one at a time, session after session, in process."""
    data = tmp / "sequential"
    svc = build_service(load_settings(data_dir=data, redis_url=None, api_keys=None, api_keys_file=None,
                                      embedded_workers=0))
    m = svc.create_map("default", "seq", CONFIG)
    for s in range(SESSIONS):
        for i in range(PER_SESSION):
            assert svc.add_keyframe("default", m.map_id, _kf(s, i), KeyframeMeta.model_validate(_meta(s, i)),
                                    _image(s, i)).created
    ref = fingerprint(data, m.map_id)
    assert ref["received"] == SESSIONS * PER_SESSION and 0 < ref["selected"] < ref["received"]
    assert ref["submaps"] >= 2 * SESSIONS
    return ref


class Fleet:
    """One thread per session uploading its keyframes in order, each re-sent until it gets a 2xx (a crashed
    API answers nothing; the client retries, as a robot does). ``acked``: keyframes answered 2xx."""

    def __init__(self, urls: Callable[[int], list[str]], map_id: str) -> None:
        self.urls, self.map_id = urls, map_id
        self.acked: set[str] = set()
        self.codes: dict[int, int] = {}
        self._guard = threading.Lock()
        self.threads = [threading.Thread(target=self._session, args=(s,)) for s in range(SESSIONS)]

    def _session(self, s: int) -> None:
        clients = {u: httpx.Client(base_url=u, timeout=30) for u in self.urls(s)}
        try:
            for i in range(PER_SESSION):
                body = json.dumps(_meta(s, i)).encode()
                for attempt in range(600):
                    url = self.urls(s)[attempt % len(self.urls(s))]
                    try:
                        r = clients[url].put(f"/v1/maps/{self.map_id}/keyframes/{_kf(s, i)}", files={
                            "meta": ("meta.json", body, "application/json"),
                            "image": ("image", _image(s, i), "image/jpeg")})
                        code = r.status_code
                    except httpx.HTTPError:
                        code = 0
                    with self._guard:
                        self.codes[code] = self.codes.get(code, 0) + 1
                        if code in (200, 201):
                            self.acked.add(_kf(s, i))
                            break
                    assert code in (0, 500, 502, 503), code  # only "not there" or "unavailable" is retried
                    time.sleep(0.05)
                else:
                    raise AssertionError(f"{_kf(s, i)} was never accepted")
        finally:
            for c in clients.values():
                c.close()

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def wait_acked(self, n: int, timeout: float = 120) -> set[str]:
        t_end = time.monotonic() + timeout
        while len(self.acked) < n:
            assert time.monotonic() < t_end, f"only {len(self.acked)} keyframes accepted"
            time.sleep(0.005)
        with self._guard:
            return set(self.acked)

    def join(self) -> None:
        for t in self.threads:
            t.join(300)
            assert not t.is_alive()


def _create_map(url: str) -> str:
    with httpx.Client(base_url=url, timeout=30) as c:
        r = c.post("/v1/maps", json={"name": "fleet", "config": CONFIG})
        assert r.status_code == 201, r.text
        return str(r.json()["map_id"])


def _assert_acked_durable(data_dir: Path, map_id: str, acked: set[str]) -> dict[str, Any]:
    """Right after the SIGKILL, on disk: every acknowledged keyframe complete, and counted."""
    fp = fingerprint(data_dir, map_id)
    assert acked <= set(fp["keyframes"]), sorted(acked - set(fp["keyframes"]))
    assert fp["received"] >= len(acked)
    return fp


def test_concurrent_uploads_into_one_map_equal_a_sequential_run(tmp_path: Path) -> None:
    ref = sequential_reference(tmp_path)
    data, port = tmp_path / "data", free_port()
    proc = start_server(data, port)
    try:
        url = f"http://127.0.0.1:{port}"
        map_id = _create_map(url)
        fleet = Fleet(lambda s: [url], map_id)
        fleet.start()
        fleet.join()
        assert set(fleet.codes) == {201}, fleet.codes
        groups = {ln.split()[0]: float(ln.split()[1]) for ln in httpx.get(f"{url}/metrics").text.splitlines()
                  if ln.startswith("scarf_upload_group_size_")}
    finally:
        stop_server(proc)
    assert fingerprint(data, map_id) == ref
    # every upload committed in exactly one group (one state write per group): the group-size metric counts them
    assert groups["scarf_upload_group_size_sum"] == len(fleet.acked) == SESSIONS * PER_SESSION
    assert 0 < groups["scarf_upload_group_size_count"] <= len(fleet.acked)


def _sigkill_during_concurrent_uploads(tmp_path: Path, **env: str) -> dict[str, Any]:
    """A fleet into one map, the API SIGKILLed a third of the way, restarted, the fleet finishing: every
    acknowledged keyframe complete right after the kill, and in the end exactly the sequential run's state."""
    ref = sequential_reference(tmp_path)
    data, port = tmp_path / "data", free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_server(data, port, **env)
    try:
        map_id = _create_map(url)
        fleet = Fleet(lambda s: [url], map_id)
        fleet.start()
        acked = fleet.wait_acked(SESSIONS * PER_SESSION // 3)
        proc.kill()  # SIGKILL while about a dozen uploads are in flight
        proc.wait(10)
        before = _assert_acked_durable(data, map_id, acked)
        proc = start_server(data, port, **env)
        fleet.join()  # every session re-sends what was not answered, and goes on
        assert fleet.codes.get(0), fleet.codes  # uploads were cut off by the kill
    finally:
        stop_server(proc)
    after = fingerprint(data, map_id)
    assert after == ref  # nothing lost, nothing counted twice, the same selection and batches
    assert all(after["keyframes"][k] == before["keyframes"][k] for k in acked)
    return {"data": data, "map_id": map_id}


@pytest.mark.slow  # a server process killed mid-group
def test_api_sigkilled_during_concurrent_uploads_loses_no_acknowledged_keyframe(tmp_path: Path) -> None:
    _sigkill_during_concurrent_uploads(tmp_path)


@pytest.mark.slow
def test_api_sigkilled_while_state_segments_are_sealed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same with two submaps per sealed segment of the map state (``SEGMENT_SUBMAPS``, set in the server
    process by a ``sitecustomize`` of this test's own): the kill falls among groups that write segments."""
    from scarf_service.storage import repository

    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import scarf_service.storage.repository as r\nr.SEGMENT_SUBMAPS = 2\n")
    monkeypatch.setattr(repository, "SEGMENT_SUBMAPS", 2)  # the sequential reference and the checks too
    run = _sigkill_during_concurrent_uploads(tmp_path, PYTHONPATH=str(site))
    st = MapRepository(LocalStorage(run["data"])).get_state("default", run["map_id"])
    assert len(st.submap_segments) == len(st.submaps) // 2 >= SESSIONS  # the state was in segments throughout


@pytest.mark.slow  # two API processes and Redis, one killed
@pytest.mark.redis
def test_two_apis_with_redis_one_sigkilled_during_concurrent_uploads(tmp_path: Path) -> None:
    ref = sequential_reference(tmp_path)
    c = Cluster(tmp_path)
    try:
        env = c.env(SCARF_EMBEDDED_WORKERS="0", SCARF_LOG_LEVEL="WARNING")
        ports = [free_port(), free_port()]
        urls = [f"http://127.0.0.1:{p}" for p in ports]

        def api(k: int) -> Any:
            proc = c._spawn(f"api{k}", ["serve", "--host", "127.0.0.1", "--port", str(ports[k])], env)
            t_end = time.monotonic() + 60
            while True:
                try:
                    if httpx.get(urls[k] + "/healthz", timeout=1).status_code == 200:
                        return proc
                except httpx.HTTPError:
                    pass
                assert proc.alive() and time.monotonic() < t_end, proc.text()[-3000:]
                time.sleep(0.1)

        first = api(0)
        api(1)
        map_id = _create_map(urls[0])
        # session s talks to API s % 2 first and goes to the other one when it does not answer
        fleet = Fleet(lambda s: [urls[s % 2], urls[1 - s % 2]], map_id)
        fleet.start()
        acked = fleet.wait_acked(SESSIONS * PER_SESSION // 3)
        c.kill(first)
        before = _assert_acked_durable(c.data_dir, map_id, acked)
        api(0)
        fleet.join()
        assert fleet.codes.get(0), fleet.codes
    finally:
        c.close()
    after = fingerprint(c.data_dir, map_id)
    assert after == ref
    assert all(after["keyframes"][k] == before["keyframes"][k] for k in acked)


def test_a_counted_keyframe_whose_upload_died_is_completed_by_later_commits(tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A crash after the group's state.json and before one member's meta.json, never retried: a later group
    writes that meta.json from ``recent_keyframes`` once the record is ``ORPHAN_S`` old (0 here)."""
    from scarf_service.storage import repository

    monkeypatch.setattr(repository, "ORPHAN_S", 0.0)
    svc = build_service(load_settings(data_dir=tmp_path, redis_url=None, api_keys=None, api_keys_file=None,
                                      embedded_workers=0))
    m = svc.create_map("default", "orphan", CONFIG)

    def put(i: int) -> bool:
        return svc.add_keyframe("default", m.map_id, _kf(0, i), KeyframeMeta.model_validate(_meta(0, i)),
                                _image(0, i)).created

    assert all(put(i) for i in range(3))
    orphan = tmp_path / "tenants/default/maps" / m.map_id / "keyframes" / _kf(0, 1) / "meta.json"
    expected = orphan.read_bytes()
    orphan.unlink()  # what the crash left: counted in state.json, no meta.json
    assert all(put(i) for i in range(3, 3 + repository.RECENT_KEYFRAMES))
    assert orphan.read_bytes() == expected
    assert not put(1)  # a late re-send is answered from the stored keyframe, not counted again
    assert svc.status("default", m.map_id).keyframes.received == 3 + repository.RECENT_KEYFRAMES
