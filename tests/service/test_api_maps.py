"""REST API over real HTTP: maps, authentication, tenancy isolation, ops endpoints, problem+json."""

from __future__ import annotations

import httpx
import pytest

from scarf_service.config import load_settings
from scarf_service.errors import ConfigError
from scarf_service.http.app import check_bind
from tests.service.api_support import SMALL_MAP, assert_problem, jpeg, meta, upload

STATUS_KEYS = {"map_id", "name", "config", "created_at", "keyframes", "submaps", "map_version",
               "trajectory_version", "idle", "last_error"}


def test_map_lifecycle(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    r = c.post("/v1/maps", json={"name": "lab", "config": SMALL_MAP})
    assert r.status_code == 201
    m = r.json()
    assert r.headers["location"] == f"/v1/maps/{m['map_id']}"
    assert set(m) >= STATUS_KEYS
    assert m["name"] == "lab" and m["config"]["batch_size"] == 4 and m["config"]["overlap"] == 1  # defaults filled
    assert m["keyframes"] == {"received": 0, "selected": 0}
    assert m["submaps"] == {"total": 0, "pending": 0, "processing": 0, "done": 0, "failed": 0}
    assert m["map_version"] == 0 and m["trajectory_version"] == 0 and m["idle"] is True and m["last_error"] is None

    r2 = c.post("/v1/maps", json={})  # name and config are optional
    assert r2.status_code == 201 and r2.json()["name"] is None
    assert [x["map_id"] for x in c.get("/v1/maps").json()] == [m["map_id"], r2.json()["map_id"]]
    assert c.get(r.headers["location"]).json()["map_id"] == m["map_id"]

    assert upload(c, m["map_id"], "kf-0", meta(0), jpeg()).status_code == 201
    map_dir = live_server.data_dir / "tenants" / "default" / "maps" / m["map_id"]
    assert (map_dir / "keyframes" / "kf-0" / "meta.json").exists()
    r = c.delete(f"/v1/maps/{m['map_id']}")
    assert r.status_code == 204 and r.content == b""
    assert not map_dir.exists()  # all its data
    assert_problem(c.get(f"/v1/maps/{m['map_id']}"), 404, m["map_id"])
    assert_problem(c.delete(f"/v1/maps/{m['map_id']}"), 404)
    assert_problem(c.get(f"/v1/maps/{m['map_id']}/keyframes/kf-0"), 404)
    assert [x["map_id"] for x in c.get("/v1/maps").json()] == [r2.json()["map_id"]]


def test_map_requests_refused(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    assert_problem(c.post("/v1/maps", json={"config": {"batch_sise": 4}}), 422, "batch_sise")  # unknown key
    assert_problem(c.post("/v1/maps", json={"config": {"batch_size": 1}}), 422, "batch_size")
    assert_problem(c.post("/v1/maps", json={"config": {"depth_source": "lidar"}}), 422, "depth_source")
    assert_problem(c.post("/v1/maps", json={"config": {"matcher": "orb"}}), 422, "matcher")
    assert_problem(c.post("/v1/maps", json={"colour": "red"}), 422, "colour")
    assert_problem(c.post("/v1/maps", content=b"{not json", headers={"content-type": "application/json"}), 422)
    assert_problem(c.get("/v1/maps/m-doesnotexist"), 404)
    assert_problem(c.get("/v1/maps/" + "a" * 129), 422, "map_id")
    assert_problem(c.get("/v1/maps/bad%20id"), 422, "map_id")
    assert_problem(c.get("/v1/maps/bad%20id/submaps"), 422, "map_id")
    assert_problem(c.put("/v1/maps"), 405)
    assert_problem(c.get("/v1/nothing-here"), 404)
    every_config_key = {"batch_size": 5, "overlap": 2, "depth_source": "uploaded", "use_pose_input": False,
                        "matcher": "sift", "keyframe_selection": "fixed", "tau_t": 0.3, "tau_t_max": 2.0,
                        "tau_r_deg": 15.0, "min_dt": 0.1, "alpha": 10.0, "confidence_percentile": 30.0,
                        "fusion_depth_threshold": 0.1, "frame_scale_opt": False, "submap_scale_opt": False,
                        "point_fusion": False, "processing_resolution": 518}
    r = c.post("/v1/maps", json={"config": every_config_key})
    assert r.status_code == 201
    assert {k: r.json()["config"][k] for k in every_config_key} == every_config_key


def test_ops_endpoints(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url)
    r = c.get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "ok"
    r = c.get("/readyz")
    assert r.status_code == 200 and r.json()["checks"] == {"storage": "ok", "queue": "ok", "workers": "ok"}
    assert r.json()["workers"] == 1 and r.json()["free_bytes"] > 0
    c.post("/v1/maps", json={})
    r = c.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    assert "scarf_http_requests_total" in r.text and "scarf_queue_depth" in r.text
    assert r.headers["x-request-id"]
    assert c.get("/healthz", headers={"X-Request-ID": "abc123"}).headers["x-request-id"] == "abc123"


def test_authentication_and_tenancy(live_server_factory, tmp_path) -> None:  # type: ignore[no-untyped-def]
    keys_file = tmp_path / "keys"
    keys_file.write_text("# fleet C\ntenantC:keyC\n")
    srv = live_server_factory(api_keys="tenantA:keyA,tenantB:keyB", api_keys_file=keys_file)
    anon = httpx.Client(base_url=srv.url)
    a = httpx.Client(base_url=srv.url, headers={"Authorization": "Bearer keyA"})
    b = httpx.Client(base_url=srv.url, headers={"Authorization": "Bearer keyB"})
    cc = httpx.Client(base_url=srv.url, headers={"Authorization": "Bearer keyC"})

    for r in (anon.get("/v1/maps"), anon.post("/v1/maps", json={}),
              anon.get("/v1/maps", headers={"Authorization": "Bearer wrong"}),
              anon.get("/v1/maps", headers={"Authorization": "Basic a2V5QQ=="}),
              anon.get("/v1/maps", headers={"Authorization": "Bearer keyA-but-longer"})):
        assert_problem(r, 401)
        assert r.headers["www-authenticate"] == "Bearer"
        assert "keyA" not in r.text
    assert anon.get("/healthz").status_code == 200  # ops endpoints are open

    ma = a.post("/v1/maps", json={"name": "a", "config": SMALL_MAP}).json()["map_id"]
    assert upload(a, ma, "kf-0", meta(0), jpeg()).status_code == 201
    assert cc.post("/v1/maps", json={}).status_code == 201  # a key from SCARF_API_KEYS_FILE
    assert [m["map_id"] for m in a.get("/v1/maps").json()] == [ma]
    assert b.get("/v1/maps").json() == []

    # another tenant's map is a 404 everywhere, exactly like a missing one
    missing = assert_problem(b.get("/v1/maps/m-000000000000"), 404)
    other = assert_problem(b.get(f"/v1/maps/{ma}"), 404)
    assert other["title"] == missing["title"]
    base = f"/v1/maps/{ma}"
    for r in (b.get(f"{base}/keyframes/kf-0"), upload(b, ma, "kf-1", meta(1), jpeg()),
              b.post(f"{base}/flush"), b.get(f"{base}/trajectory"),
              b.put(f"{base}/trajectory", json={"poses": []}), b.get(f"{base}/submaps"),
              b.get(f"{base}/submaps/sm-000000/points.ply"), b.get(f"{base}/map.ply"),
              b.get(f"{base}/events"), b.delete(base)):
        assert_problem(r, 404)
    assert a.get(base).json()["keyframes"]["received"] == 1  # untouched by tenant B
    assert a.get(f"{base}/keyframes/kf-0").status_code == 200
    tenant_dirs = sorted(p.name for p in (srv.data_dir / "tenants").iterdir())
    assert tenant_dirs == ["tenantA", "tenantC"]


def test_open_mode_only_on_loopback(tmp_path) -> None:  # type: ignore[no-untyped-def]
    base = {"data_dir": tmp_path, "api_keys": None, "api_keys_file": None, "redis_url": None}
    check_bind(load_settings(host="127.0.0.1", **base))
    check_bind(load_settings(host="::1", **base))
    with pytest.raises(ConfigError, match="SCARF_API_KEYS"):
        check_bind(load_settings(host="0.0.0.0", **base))
    check_bind(load_settings(host="0.0.0.0", **{**base, "api_keys": "t:k"}))
