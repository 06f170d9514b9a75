"""A full disk in the embedded mode: a real `scarf serve` on a small tmpfs (mounted by the test; skipped
without root). Uploads go on until 507, the disk is then filled to the last byte while the submap jobs run;
nothing may be half-stored, and once space returns processing must fully recover: the embedded worker still
runs jobs and no submap stays failed or pending for good (issue 14, defects 1 and 8)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from scarf_service.client import ApiError, ScarfClient, keyframe_parts
from scarf_service.datasets.loader import load_dataset
from tests.reliability.conftest import start_scarf_serve, stop
from tests.reliability.support import PROBLEM, wait_complete
from tests.service.test_distributed_support import SMALL

N_FRAMES = 16
SOURCE = f"synthetic:room?frames={N_FRAMES}&seed=1"


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 64 MiB disk: a 16-frame map with its stored keyframe features (~0.5 MB per keyframe), submaps and the
    fused PLY (with normals) fits it with room to spare once the fillers are removed."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mnt)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(mnt: Path, name: str, leave: int) -> Path:
    """Fill the filesystem until about ``leave`` bytes are free (0: to the last byte)."""
    path = mnt / name
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize
    with open(path, "ab", buffering=0) as f, contextlib.suppress(OSError):  # ENOSPC at the very end
        chunk = b"\0" * (1 << 16)
        left = max(0, free - leave)
        while left > 0:
            left -= f.write(chunk[: min(len(chunk), left)]) or 0
        while leave == 0 and f.write(b"\0" * 512):
            pass
    return path


def stored_keyframes(data_dir: Path, map_id: str) -> list[str]:
    d = data_dir / "tenants" / "default" / "maps" / map_id / "keyframes"
    return sorted(p.name for p in d.iterdir() if not p.name.startswith(".")) if d.exists() else []


@pytest.mark.slow  # a server on a disk filled twice, mapping to the end
def test_full_disk_507_nothing_half_stored_then_processing_recovers(tmpfs: Path, tmp_path: Path) -> None:
    data = tmpfs / "data"
    # no free-space reserve (SCARF_MIN_FREE_BYTES=0): the writes themselves meet ENOSPC; reconciliation every 5 s
    srv, proc = start_scarf_serve(data, tmp_path / "serve.log", job_retries="1", embedded_workers="1",
                                  min_free_bytes="0", reconcile_interval_s="5")
    client = ScarfClient(srv.url, timeout=60)
    try:
        ds = load_dataset(SOURCE)
        map_id = client.create_map("full-disk", SMALL)["map_id"]
        acked: list[str] = []
        for i in range(4):  # the first submap, with space to spare: the worker runs
            client.upload(map_id, ds.frame(i))
            acked.append(ds.frame(i).keyframe_id)
        wait_complete(client, map_id, 4, timeout=120)

        # uploads until the disk is full: each answer is a 201 or a 507 that stored nothing
        fill(tmpfs, "filler-1", 400_000)
        refused = 0
        nxt = 4
        while nxt < N_FRAMES and refused < 2:
            frame = ds.frame(nxt)
            r = client.http.put(f"/v1/maps/{map_id}/keyframes/{frame.keyframe_id}", files=keyframe_parts(frame))
            if r.status_code == 507:
                refused += 1
                assert r.headers["content-type"].startswith(PROBLEM) and r.json()["status"] == 507
                assert client.http.get(f"/v1/maps/{map_id}/keyframes/{frame.keyframe_id}").status_code == 404
                assert frame.keyframe_id not in stored_keyframes(data, map_id)
                continue  # the same frame again: it must be refused the same way, not half-stored
            assert r.status_code in (201, 503), (r.status_code, r.text)
            if r.status_code == 201:
                acked.append(frame.keyframe_id)
                nxt += 1
            else:
                time.sleep(0.2)
        assert refused == 2, "the disk never filled up"
        fill(tmpfs, "filler-2", 0)  # to the last byte, while the queued submap jobs run and fail
        time.sleep(6)
        # what the failing jobs freed meanwhile (their temp files) is filled again: readiness is judged on a full disk
        fill(tmpfs, "filler-2", 0)
        assert client.http.get("/readyz").status_code == 503
        st = client.map_status(map_id)
        assert st["keyframes"]["received"] == len(acked)
        assert stored_keyframes(data, map_id) == sorted(acked)
        poses = client.http.get(f"/v1/maps/{map_id}/trajectory").json()["poses"]
        assert sorted(p["keyframe_id"] for p in poses) == sorted(acked)

        # space returns: without a restart, processing recovers
        for f in ("filler-1", "filler-2"):
            (tmpfs / f).unlink()
        assert client.http.get("/readyz").status_code == 200
        for i in range(nxt, N_FRAMES):
            client.upload(map_id, ds.frame(i))
            acked.append(ds.frame(i).keyframe_id)
        client.flush(map_id)
        t_end = time.monotonic() + 20  # a periodic reconciliation may retry failed submaps by itself;
        while time.monotonic() < t_end and client.map_status(map_id)["submaps"]["failed"]:
            time.sleep(0.5)
        for s in client.submaps(map_id):  # what is still failed, a client retries (the documented way)
            if s["state"] == "failed":
                r = client.http.post(f"/v1/maps/{map_id}/submaps/{s['submap_id']}/retry")
                assert r.status_code in (200, 202), (s["submap_id"], r.status_code, r.text)
        st = wait_complete(client, map_id, N_FRAMES, timeout=150)
        assert st["submaps"]["failed"] == 0 and st["submaps"]["done"] == st["submaps"]["total"] >= 5, st
        assert stored_keyframes(data, map_id) == sorted(acked)
        r = client.http.get(f"/v1/maps/{map_id}/map.ply")
        assert r.status_code == 200 and len(r.content) > 10_000
    except (ApiError, httpx.HTTPError, TimeoutError) as e:
        raise AssertionError(f"{type(e).__name__}: {e}\nserver log:\n{(tmp_path / 'serve.log').read_text()[-3000:]}"
                             ) from e
    finally:
        client.close()
        stop(proc)
