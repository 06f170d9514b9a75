"""The map's outputs over real HTTP: PLY normals and header, the mesh / LAS / LAZ exports, the trajectory's
session filter and TUM format, the map list without config, gzip of JSON and CORS."""

from __future__ import annotations

import gzip
import io
import re
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from scarf_service.io.trajectory import parse_tum
from tests.service.api_support import SMALL_MAP, assert_problem, depth_png, jpeg, meta, upload

_PLY_TYPES = {"float": "<f4", "uchar": "u1", "int": "<i4"}


def parse_ply(data: bytes) -> tuple[list[str], dict[str, np.ndarray]]:
    """A tiny reader of our own: (comment lines, vertex columns by name) of a binary little-endian PLY."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
    count = next(int(ln.split()[2]) for ln in lines if ln.startswith("element vertex"))
    props = [ln.split()[1:] for ln in lines if ln.startswith("property")]
    dtype = np.dtype([(name, _PLY_TYPES[kind]) for kind, name in props])
    assert len(data) - end == count * dtype.itemsize
    rec = np.frombuffer(data, dtype, count=count, offset=end)
    return [ln[8:] for ln in lines if ln.startswith("comment ")], {n: rec[n] for n in dtype.names or ()}


def _mapped_plane(c: httpx.Client) -> str:
    """A map of 4 keyframes looking down +z from z = 0 at a wall 2 m away (uploaded depth), processed."""
    m = c.post("/v1/maps", json={"name": "plane", "config": SMALL_MAP}).json()["map_id"]
    for i in range(4):
        r = upload(c, m, f"kf-{i}", meta(i), jpeg(seed=i), depth=("d.png", depth_png(), "image/png"))
        assert r.status_code == 201, r.text
    c.post(f"/v1/maps/{m}/flush")
    t_end = time.monotonic() + 120
    while not (st := c.get(f"/v1/maps/{m}").json())["idle"]:
        assert time.monotonic() < t_end, st
        time.sleep(0.2)
    assert st["submaps"]["done"] >= 1, st
    return m


def _check_plane_ply(data: bytes, map_id: str) -> int:
    """Normals unit length and toward the cameras (-z) on the wall at z = 2 m; the header says what it is."""
    comments, cols = parse_ply(data)
    assert f"map_id {map_id}" in comments and "units metres" in comments
    assert any(c.startswith("frame world") for c in comments)
    assert any(c.startswith("confidence ") and "sum" in c for c in comments)
    assert {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "confidence"} <= set(cols)
    n = np.c_[cols["nx"], cols["ny"], cols["nz"]]
    assert len(n) > 100 and np.allclose(cols["z"], 2.0, atol=0.02)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    assert np.all(n[:, 2] < -0.95)  # perpendicular to the wall, facing the cameras
    assert np.all(cols["confidence"] > 0)
    return len(n)


@pytest.mark.slow  # one mapping run, then every export of it
def test_map_and_submap_ply_have_normals_and_exports(live_server, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    o3d = pytest.importorskip("open3d")
    laspy = pytest.importorskip("laspy")
    c = httpx.Client(base_url=live_server.url, timeout=120)
    m = _mapped_plane(c)
    r = c.get(f"/v1/maps/{m}/map.ply")
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    n_points = _check_plane_ply(r.content, m)
    version = c.get(f"/v1/maps/{m}").json()["map_version"]
    assert f"map_version {version}" in parse_ply(r.content)[0]
    assert r.headers["content-disposition"] == f'attachment; filename="{m}-v{version}.ply"'
    (tmp_path / "map.ply").write_bytes(r.content)
    pc = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    assert pc.has_normals() and len(pc.points) == n_points
    assert np.all(np.asarray(pc.normals)[:, 2] < -0.95)

    sm = c.get(f"/v1/maps/{m}/submaps/sm-000000/points.ply")
    assert sm.status_code == 200
    _check_plane_ply(sm.content, m)
    assert any(c_.startswith("submap_version ") for c_ in parse_ply(sm.content)[0])

    etags = {"ply": r.headers["etag"]}
    # the mesh: a binary PLY with faces, on the wall
    mesh_r = c.get(f"/v1/maps/{m}/map.ply", params={"format": "mesh"})
    assert mesh_r.status_code == 200 and mesh_r.headers["content-type"] == "application/octet-stream"
    assert mesh_r.headers["content-disposition"] == f'attachment; filename="{m}-v{version}-mesh.ply"'
    etags["mesh"] = mesh_r.headers["etag"]
    (tmp_path / "mesh.ply").write_bytes(mesh_r.content)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert len(mesh.triangles) > 0 and np.allclose(np.asarray(mesh.vertices)[:, 2], 2.0, atol=0.05)
    assert b"element face" in mesh_r.content[:2048] and f"map_id {m}".encode() in mesh_r.content[:2048]
    # LAS and LAZ: the same points
    for fmt, media in (("las", "application/vnd.las"), ("laz", "application/vnd.laszip")):
        lr = c.get(f"/v1/maps/{m}/map.ply", params={"format": fmt})
        assert lr.status_code == 200 and lr.headers["content-type"] == media
        assert lr.headers["content-disposition"] == f'attachment; filename="{m}-v{version}.{fmt}"'
        etags[fmt] = lr.headers["etag"]
        las = laspy.read(io.BytesIO(lr.content))
        assert len(las.points) == n_points and np.allclose(np.asarray(las.z), 2.0, atol=0.02)
        assert np.all(np.asarray(las.normal_z) < -0.95)
        head = c.head(f"/v1/maps/{m}/map.ply", params={"format": fmt})
        assert head.status_code == 200 and head.headers["etag"] == etags[fmt]
        assert int(head.headers["content-length"]) == len(lr.content) and head.content == b""
        again = c.get(f"/v1/maps/{m}/map.ply", params={"format": fmt}, headers={"If-None-Match": etags[fmt]})
        assert again.status_code == 304
        part = c.get(f"/v1/maps/{m}/map.ply", params={"format": fmt}, headers={"Range": "bytes=0-99"})
        assert part.status_code == 206 and part.content == lr.content[:100]
    assert len(set(etags.values())) == 4  # one ETag per format
    # a cached export is served again, byte for byte
    assert c.get(f"/v1/maps/{m}/map.ply", params={"format": "mesh"}).content == mesh_r.content
    body = assert_problem(c.get(f"/v1/maps/{m}/map.ply", params={"format": "obj"}), 422, "format")
    assert "ply" in body["detail"]
    assert c.head(f"/v1/maps/{m}/map.ply", params={"format": "obj"}).status_code == 422

    # the PLY download is never gzipped: Range and Content-Length stay those of the file
    raw = c.get(f"/v1/maps/{m}/map.ply", headers={"Accept-Encoding": "gzip"})
    assert "content-encoding" not in raw.headers and int(raw.headers["content-length"]) == len(r.content)
    rng = c.get(f"/v1/maps/{m}/map.ply", headers={"Accept-Encoding": "gzip", "Range": "bytes=10-19"})
    assert rng.status_code == 206 and rng.content == r.content[10:20] and "content-encoding" not in rng.headers


def test_trajectory_session_filter_and_tum(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url, timeout=30)
    m = c.post("/v1/maps", json={"config": {**SMALL_MAP, "batch_size": 8}}).json()["map_id"]
    for i, session in enumerate(("a", "a", "b")):
        assert upload(c, m, f"kf-{i}", meta(i, session=session), jpeg(seed=i)).status_code == 201
    js = c.get(f"/v1/maps/{m}/trajectory").json()
    assert [p["keyframe_id"] for p in js["poses"]] == ["kf-0", "kf-1", "kf-2"]
    only_b = c.get(f"/v1/maps/{m}/trajectory", params={"session": "b"}).json()
    assert [p["keyframe_id"] for p in only_b["poses"]] == ["kf-2"] and only_b["trajectory_version"] == 0
    assert c.get(f"/v1/maps/{m}/trajectory", params={"session": "zz"}).json()["poses"] == []
    tum = c.get(f"/v1/maps/{m}/trajectory", params={"format": "tum", "session": "a"})
    assert tum.status_code == 200 and tum.headers["content-type"].startswith("text/plain")
    stamps, T = parse_tum(tum.text)
    assert np.allclose(stamps, [0.0, 0.5]) and np.allclose(T[:, :3, 3], [[0, 0, 0], [0.1, 0, 0]])
    # format wins over Accept; Accept alone still picks TUM
    forced = c.get(f"/v1/maps/{m}/trajectory", params={"format": "json"}, headers={"Accept": "text/plain"})
    assert forced.headers["content-type"].startswith("application/json")
    assert len(parse_tum(c.get(f"/v1/maps/{m}/trajectory", headers={"Accept": "text/plain"}).text)[0]) == 3
    assert_problem(c.get(f"/v1/maps/{m}/trajectory", params={"format": "csv"}), 422, "format")


def test_map_list_leaves_config_out_unless_asked(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url, timeout=30)
    ids = [c.post("/v1/maps", json={"name": f"m{i}", "config": {"batch_size": 5}}).json()["map_id"] for i in range(3)]
    lean = c.get("/v1/maps").json()
    assert [x["map_id"] for x in lean] == ids and all("config" not in x for x in lean)
    assert {"name", "keyframes", "submaps", "map_version", "idle"} <= set(lean[0])
    full = c.get("/v1/maps", params={"include": "config"}).json()
    assert all(x["config"]["batch_size"] == 5 for x in full)
    page = c.get("/v1/maps", params={"include": "config", "limit": 2})
    assert "include=config" in page.headers["link"] and all("config" in x for x in page.json())
    assert c.get(f"/v1/maps/{ids[0]}").json()["config"]["batch_size"] == 5  # one map: always with it
    assert_problem(c.get("/v1/maps", params={"include": "everything"}), 422, "include")


def test_gzip_for_json_only(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url, timeout=30)
    for i in range(3):
        c.post("/v1/maps", json={"name": f"gz{i}"})
    raw = httpx.get(f"{live_server.url}/v1/maps?include=config", headers={"Accept-Encoding": "gzip"})
    assert raw.headers["content-encoding"] == "gzip" and "accept-encoding" in raw.headers["vary"].lower()
    with httpx.stream("GET", f"{live_server.url}/v1/maps?include=config",
                      headers={"Accept-Encoding": "gzip"}) as s:
        packed = b"".join(s.iter_raw())
    assert int(s.headers["content-length"]) == len(packed) and gzip.decompress(packed) == raw.content
    assert len(packed) < len(raw.content)
    plain = httpx.get(f"{live_server.url}/v1/maps?include=config", headers={"Accept-Encoding": "identity"})
    assert "content-encoding" not in plain.headers and plain.json() == raw.json()
    refused = httpx.get(f"{live_server.url}/v1/maps?include=config", headers={"Accept-Encoding": "gzip;q=0"})
    assert "content-encoding" not in refused.headers
    small = httpx.get(f"{live_server.url}/healthz", headers={"Accept-Encoding": "gzip"})
    assert small.status_code == 200 and "content-encoding" not in small.headers  # under the minimum size
    problem = httpx.get(f"{live_server.url}/v1/maps/m-000000000000", headers={"Accept-Encoding": "gzip"})
    assert problem.status_code == 404 and "content-encoding" not in problem.headers  # errors pass untouched


def test_gzip_off_and_cors(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    default = live_server_factory(gzip_min_bytes=0)
    for i in range(3):
        httpx.post(f"{default.url}/v1/maps", json={"name": f"x{i}"})
    r = httpx.get(f"{default.url}/v1/maps?include=config", headers={"Origin": "https://viewer.example",
                                                                     "Accept-Encoding": "gzip"})
    assert "content-encoding" not in r.headers and "access-control-allow-origin" not in r.headers  # both off
    pre = httpx.options(f"{default.url}/v1/maps", headers={"Origin": "https://viewer.example",
                                                          "Access-Control-Request-Method": "GET"})
    assert "access-control-allow-origin" not in pre.headers

    srv = live_server_factory(cors_origins="https://viewer.example, https://other.example/")
    pre = httpx.options(f"{srv.url}/v1/maps", headers={
        "Origin": "https://viewer.example", "Access-Control-Request-Method": "PUT",
        "Access-Control-Request-Headers": "authorization, if-match"})
    assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == "https://viewer.example"
    assert "PUT" in pre.headers["access-control-allow-methods"]
    assert {"authorization", "if-match"} <= set(re.split(r",\s*", pre.headers["access-control-allow-headers"].lower()))
    got = httpx.get(f"{srv.url}/v1/maps", headers={"Origin": "https://other.example"})
    assert got.headers["access-control-allow-origin"] == "https://other.example"
    assert "etag" in got.headers["access-control-expose-headers"].lower()
    stranger = httpx.get(f"{srv.url}/v1/maps", headers={"Origin": "https://evil.example"})
    assert stranger.status_code == 200 and "access-control-allow-origin" not in stranger.headers
