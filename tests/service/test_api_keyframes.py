"""REST API over real HTTP: keyframe uploads, idempotency and conflicts, every limit and bad input,
backpressure (503), a full disk (507) with nothing half-stored."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.service.api_support import SMALL_MAP, assert_problem, depth_png, jpeg, meta, npy, png, upload


@pytest.fixture
def api(live_server) -> tuple[httpx.Client, str]:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    return c, c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]


def test_upload_created_idempotent_conflict(api) -> None:  # type: ignore[no-untyped-def]
    c, m = api
    r = upload(c, m, "kf-0", meta(0), jpeg(), depth=("d.png", depth_png(), "image/png"))
    assert r.status_code == 201, r.text
    assert r.json() == {"keyframe_id": "kf-0", "selected": True, "reason": r.json()["reason"], "submap_id": None}
    assert r.headers["location"] == f"/v1/maps/{m}/keyframes/kf-0"
    again = upload(c, m, "kf-0", meta(0), jpeg(), depth=("d.png", depth_png(), "image/png"))
    assert again.status_code == 200 and again.json() == r.json()
    assert_problem(upload(c, m, "kf-0", meta(0), jpeg(seed=1)), 409, "kf-0")  # other image
    assert_problem(upload(c, m, "kf-0", meta(0, timestamp=9.0), jpeg()), 409)  # other metadata
    assert_problem(upload(c, m, "kf-0", meta(0), jpeg()), 409)  # without the depth it had
    st = c.get(f"/v1/maps/{m}").json()
    assert st["keyframes"] == {"received": 1, "selected": 1}

    rec = c.get(f"/v1/maps/{m}/keyframes/kf-0").json()
    assert rec["keyframe_id"] == "kf-0" and rec["selected"] is True and rec["has_depth"] is True
    assert rec["camera"]["width"] == 64 and rec["position"] == [0.0, 0.0, 0.0] and rec["submap_ids"] == []
    assert_problem(c.get(f"/v1/maps/{m}/keyframes/kf-missing"), 404, "kf-missing")

    # float32 .npy depth and confidence, a PNG image, a keyframe that completes a batch of 4 -> its submap
    for i in (1, 2):
        assert upload(c, m, f"kf-{i}", meta(i), png(seed=i), image_type="image/png").status_code == 201
    r = upload(c, m, "kf-3", meta(3), jpeg(),
               depth=("d.npy", npy(np.full((48, 64), 1.5, np.float32)), "application/octet-stream"),
               confidence=("c.npy", npy(np.ones((48, 64), np.float32)), "application/octet-stream"))
    assert r.status_code == 201, r.text
    assert r.json()["submap_id"] == "sm-000000"
    rec = c.get(f"/v1/maps/{m}/keyframes/kf-3").json()
    assert rec["submap_ids"] == ["sm-000000"] and rec["has_confidence"] is True
    subs = c.get(f"/v1/maps/{m}/submaps").json()
    assert [s["keyframe_ids"] for s in subs] == [["kf-0", "kf-1", "kf-2", "kf-3"]]


def test_adaptive_selection_reports_reasons(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    m = c.post("/v1/maps", json={"config": {"keyframe_selection": "adaptive"}}).json()["map_id"]
    first = upload(c, m, "a", meta(0), jpeg()).json()
    assert first["selected"] is True and first["reason"]
    near = upload(c, m, "b", meta(0, timestamp=0.01), jpeg(seed=2)).json()  # no motion, 10 ms later
    assert near["selected"] is False and near["reason"]
    assert c.get(f"/v1/maps/{m}").json()["keyframes"] == {"received": 2, "selected": 1}


def test_bad_metadata_and_ids_are_422(api) -> None:  # type: ignore[no-untyped-def]
    c, m = api
    cam = meta()["camera"]
    cases = {
        "orientation_xyzw": meta(pose={"position": [0, 0, 0], "orientation_xyzw": [0, 0, 0, 1.01]}),
        "position": meta(pose={"position": [0, 0], "orientation_xyzw": [0, 0, 0, 1]}),
        "finite": json.dumps(meta(pose={"position": [0, float("nan"), 0], "orientation_xyzw": [0, 0, 0, 1]})),
        "timestamp": json.dumps(meta(timestamp=float("inf"))),
        "fx": meta(camera={**cam, "fx": -5.0}),
        "model": meta(camera={**cam, "model": "kannala"}),
        "camera says": meta(camera={**cam, "width": 65}),
        "colour": meta(colour="red"),
        "JSON": "{not json",
        "session": meta(session="a b"),
        "depth_scale": meta(depth_scale=0),
    }
    for needle, body in cases.items():
        assert_problem(upload(c, m, "kf-x", body, jpeg()), 422, needle)
    assert_problem(upload(c, m, "kf-x", meta(), None), 422, "image")  # missing part
    assert_problem(upload(c, m, "kf-x", meta(), jpeg(), depth=("d.png", depth_png(32, 24), "image/png")),
                   422, "depth is 32x24")
    assert_problem(upload(c, m, "kf-x", meta(), jpeg(), depth=("d.npy", npy(np.ones((48, 64), np.int16)),
                                                                 "application/octet-stream")), 422, "float")
    assert_problem(upload(c, m, "kf-x", meta(), jpeg(), extra=("x", b"1", "text/plain")), 422, "unexpected part")
    for bad in ("bad%20id", "a" * 129, "kf$1", "kf:1", "%C3%A9"):
        assert_problem(upload(c, m, bad, meta(), jpeg()), 422, "keyframe_id")
    assert_problem(upload(c, "bad%20map", "kf-x", meta(), jpeg()), 422, "map_id")
    assert_problem(upload(c, "m-nosuchmap", "kf-x", meta(), jpeg()), 404)
    # within 1e-3 of unit length: accepted and normalized
    r = upload(c, m, "kf-q", meta(pose={"position": [0, 0, 0], "orientation_xyzw": [0, 0, 0, 1.0005]}), jpeg())
    assert r.status_code == 201
    assert c.get(f"/v1/maps/{m}/keyframes/kf-q").json()["orientation_xyzw"] == [0.0, 0.0, 0.0, 1.0]
    assert c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] == 1  # nothing refused was stored


def test_content_types_are_415(api) -> None:  # type: ignore[no-untyped-def]
    c, m = api
    url = f"/v1/maps/{m}/keyframes/kf-x"
    assert_problem(c.put(url, json=meta()), 415, "multipart/form-data")
    assert_problem(c.put(url, content=b"raw"), 415)
    gif = b"GIF89a" + b"\0" * 64
    assert_problem(upload(c, m, "kf-x", meta(), gif, image_type="image/gif"), 415, "image/gif")
    assert_problem(upload(c, m, "kf-x", meta(), gif, image_type="application/octet-stream"), 415, "image")
    assert_problem(upload(c, m, "kf-x", meta(), npy(np.zeros((48, 64), np.float32)),
                          image_type="application/octet-stream"), 415, "npy")
    assert_problem(upload(c, m, "kf-x", meta(), jpeg(), image_type="text/plain"), 415)
    assert_problem(upload(c, m, "kf-x", meta(), jpeg(), depth=("d.jpg", jpeg(), "image/jpeg")), 415, "depth")
    assert_problem(upload(c, m, "kf-x", meta(), jpeg(), depth=("d.png", jpeg(), "image/png")), 415, "jpeg")
    files = {"meta": ("m", json.dumps(meta()).encode(), "application/xml"), "image": ("i", jpeg(), "image/jpeg")}
    assert_problem(c.put(url, files=files), 415, "meta")
    assert_problem(c.put(f"/v1/maps/{m}/trajectory", content=b"<poses/>",
                         headers={"content-type": "application/xml"}), 415)
    assert c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] == 0


def test_size_limits_are_413(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    srv = live_server_factory(max_part_bytes=200_000, max_image_pixels=300 * 300)
    c = httpx.Client(base_url=srv.url)
    m = c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]
    big = png(300, 300)  # random pixels: ~270 kB
    assert len(big) > 200_000
    assert_problem(upload(c, m, "kf-x", meta(w=300, h=300), big, image_type="image/png"), 413, "200000 bytes")
    # pixel limits from the header, before decoding: 301x300 > 300*300 pixels; 4097 on a side
    assert_problem(upload(c, m, "kf-x", meta(w=301, h=300), jpeg(301, 300)), 413, "301x300")
    assert_problem(upload(c, m, "kf-x", meta(w=4097, h=1), png(4097, 1), image_type="image/png"), 413, "4097")
    assert_problem(upload(c, m, "kf-x", meta(w=300, h=300), jpeg(300, 300),
                          depth=("d.npy", npy(np.zeros((300, 301), np.float32)), "application/octet-stream")),
                   413, "depth")
    big_meta = meta(w=300, h=300, pad="x" * 250_000)
    assert_problem(upload(c, m, "kf-x", big_meta, jpeg(300, 300)), 413, "meta")
    assert upload(c, m, "kf-ok", meta(w=300, h=300), jpeg(300, 300)).status_code == 201  # at the limit
    assert c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] == 1


def test_backpressure_503_then_accepts(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    srv = live_server_factory(embedded_workers=0, max_queue_depth=1)  # nothing runs: the queue only grows
    c = httpx.Client(base_url=srv.url)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 2}}).json()["map_id"]
    assert upload(c, m, "kf-0", meta(0), jpeg()).status_code == 201
    r = upload(c, m, "kf-1", meta(1), jpeg())
    assert r.status_code == 201 and r.json()["submap_id"] == "sm-000000"  # one submap job queued = the limit
    st = c.get(f"/v1/maps/{m}").json()
    assert st["idle"] is False and st["submaps"]["pending"] == 1
    for _ in range(2):
        r = upload(c, m, "kf-2", meta(2), jpeg())
        assert_problem(r, 503, "retry")
        assert int(r.headers["retry-after"]) > 0
    assert_problem(c.get(f"/v1/maps/{m}/keyframes/kf-2"), 404)  # refused = not stored
    assert upload(c, m, "kf-1", meta(1), jpeg()).status_code == 200  # accepted ones stay answerable
    app = srv.app.state.components  # now let one real worker take the queued job: the queue drains
    svc = app.service
    svc.queue.workers = 1
    svc.queue.start(app.runner, app.runner.on_failure)
    try:
        assert svc.queue.join(120)
        assert upload(c, m, "kf-2", meta(2), jpeg()).status_code == 201
    finally:
        svc.queue.stop()
    assert c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] == 3


@pytest.fixture
def small_disk(tmp_path: Path):  # type: ignore[no-untyped-def]
    """A real 2 MiB filesystem (tmpfs; needs root), so that writes fail with ENOSPC."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(mnt: Path, leave: int) -> Path:
    """Fill the filesystem so that about ``leave`` bytes stay free."""
    filler = mnt / "filler"
    with contextlib.suppress(FileNotFoundError):
        filler.unlink()
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, free - leave))
    return filler


def test_full_disk_is_507_and_nothing_half_stored(live_server_factory, small_disk: Path) -> None:
    # no reserve (SCARF_MIN_FREE_BYTES 0): every write of the upload path meets ENOSPC in turn
    srv = live_server_factory(data_dir=small_disk / "data", min_free_bytes=0)
    c = httpx.Client(base_url=srv.url)
    m = c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]
    kf_dir = srv.data_dir / "tenants" / "default" / "maps" / m / "keyframes"
    image = png(160, 120, seed=3)  # ~58 kB
    stored = 0
    outcomes = set()
    # every amount of free space from "not even the image" to "everything fits", one 4 kB page at a time
    for pages in range(0, 24):
        filler = _fill(small_disk, pages * 4096)
        kf = f"kf-{pages:02d}"
        r = upload(c, m, kf, meta(stored, w=160, h=120), image, image_type="image/png")
        filler.unlink()
        outcomes.add(r.status_code)
        st = c.get(f"/v1/maps/{m}").json()
        if r.status_code == 507:
            assert_problem(r, 507, "full")
            assert not (kf_dir / kf).exists(), sorted(p.name for p in (kf_dir / kf).iterdir())
            assert_problem(c.get(f"/v1/maps/{m}/keyframes/{kf}"), 404)
        else:
            assert r.status_code == 201, r.text
            stored += 1
            assert c.get(f"/v1/maps/{m}/keyframes/{kf}").status_code == 200
        assert st["keyframes"]["received"] == stored
        assert sorted(p.name for p in kf_dir.iterdir() if not p.name.startswith(".")) == \
            sorted(k["keyframe_id"] for k in c.get(f"/v1/maps/{m}/trajectory").json()["poses"])
    assert outcomes == {201, 507}
    filler = _fill(small_disk, 0)
    assert_problem(c.post("/v1/maps", json={}), 507)
    assert_problem(c.get("/readyz"), 503, "storage")
    filler.unlink()
    assert c.get("/readyz").status_code == 200
    assert len(c.get("/v1/maps").json()) == 1  # the refused map left nothing behind
