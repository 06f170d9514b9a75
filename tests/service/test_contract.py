"""The contract in api/openapi.json says what the server does: every reference resolves, every error an operation
can give is listed as the problem+json the server sends, MapConfig is the config schema (while the server still
validates config as before), every field is described, operation ids are readable; /docs works offline; HEAD on
the PLY downloads; the start-up warning for a misspelt SCARF_* variable."""

from __future__ import annotations

import json
import logging
import re
import shutil
import subprocess
from collections.abc import Iterator
from html.parser import HTMLParser
from importlib.metadata import version
from pathlib import Path
from typing import Any

import httpx
import pytest

from scarf_service import cli
from scarf_service.config import unknown_env_vars, warn_unknown_env
from scarf_service.engine.config import MapConfig
from scarf_service.http.contract import OPERATION_ERRORS, undocumented
from tests.service.api_support import PROBLEM, SMALL_MAP, assert_problem, depth_png, jpeg, meta, upload

API = Path(__file__).resolve().parents[2] / "api" / "openapi.json"
DOC: dict[str, Any] = json.loads(API.read_text())
SCHEMAS: dict[str, Any] = DOC["components"]["schemas"]

OPERATION_IDS = {
    ("post", "/v1/maps"): "create_map", ("get", "/v1/maps"): "list_maps", ("get", "/v1/maps/{map_id}"): "get_map",
    ("delete", "/v1/maps/{map_id}"): "delete_map", ("post", "/v1/maps/{map_id}/reconcile"): "reconcile_map",
    ("post", "/v1/maps/{map_id}/flush"): "flush_map",
    ("put", "/v1/maps/{map_id}/keyframes/{keyframe_id}"): "put_keyframe",
    ("get", "/v1/maps/{map_id}/keyframes/{keyframe_id}"): "get_keyframe",
    ("put", "/v1/maps/{map_id}/trajectory"): "update_trajectory",
    ("get", "/v1/maps/{map_id}/trajectory"): "get_trajectory",
    ("get", "/v1/maps/{map_id}/submaps"): "list_submaps",
    ("post", "/v1/maps/{map_id}/submaps/{submap_id}/retry"): "retry_submap",
    ("get", "/v1/maps/{map_id}/submaps/{submap_id}/points.ply"): "get_submap_ply",
    ("head", "/v1/maps/{map_id}/submaps/{submap_id}/points.ply"): "head_submap_ply",
    ("get", "/v1/maps/{map_id}/map.ply"): "get_map_ply", ("head", "/v1/maps/{map_id}/map.ply"): "head_map_ply",
    ("get", "/v1/maps/{map_id}/events"): "map_events", ("get", "/healthz"): "healthz", ("get", "/readyz"): "readyz",
    ("get", "/metrics"): "metrics",
}


def operations() -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, ops in DOC["paths"].items():
        for method, op in ops.items():
            yield method, path, op


def refs(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "$ref":
                yield v
            else:
                yield from refs(v)
    elif isinstance(node, list):
        for v in node:
            yield from refs(v)


def test_every_reference_resolves() -> None:
    found = set(refs(DOC))
    assert "#/components/schemas/TrajectoryUpdate" in found and "#/components/schemas/MapConfig" in found
    missing = {r for r in found if r.removeprefix("#/components/schemas/") not in SCHEMAS}
    assert not missing, missing
    assert all(r.startswith("#/components/schemas/") for r in found)


def test_operation_ids_are_readable_and_unique() -> None:
    have = {(m, p): op["operationId"] for m, p, op in operations()}
    assert have == OPERATION_IDS
    assert len(set(have.values())) == len(have)


def test_every_error_is_a_problem() -> None:
    assert "HTTPValidationError" not in SCHEMAS and "ValidationError" not in SCHEMAS
    problem = SCHEMAS["Problem"]
    assert set(problem["properties"]) == {"type", "title", "status", "detail", "instance"}
    assert set(problem["required"]) == {"title", "status"}
    for method, path, op in operations():
        listed = sorted(int(c) for c in op["responses"] if int(c) >= 400)
        assert listed == sorted(OPERATION_ERRORS[op["operationId"]]), (method, path, listed)
        for code in listed:
            resp = op["responses"][str(code)]
            assert resp["description"], (path, code)
            if method == "head":  # a HEAD answer has no body
                assert "content" not in resp, (path, code)
            else:
                assert resp["content"] == {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}, \
                    (method, path, code)
        if 503 in listed:
            assert "Retry-After" in op["responses"]["503"]["headers"]
    upload_errors = DOC["paths"]["/v1/maps/{map_id}/keyframes/{keyframe_id}"]["put"]["responses"]
    assert {"401", "404", "409", "412", "413", "415", "422", "429", "503", "507"} <= set(upload_errors)
    v1 = [op for _, p, op in operations() if p.startswith("/v1/")]
    assert all("401" in op["responses"] and "422" in op["responses"] for op in v1)
    assert all("404" in op["responses"] for _, p, op in operations() if p.startswith("/v1/maps/{map_id}"))


def test_every_field_is_described_and_the_main_schemas_have_examples() -> None:
    assert undocumented(DOC) == []
    for name in ("MapCreate", "MapStatus", "KeyframeOut", "TrajectoryUpdate", "TrajectoryAccepted", "Problem",
                 "FlushAccepted"):
        assert SCHEMAS[name].get("examples"), name
    for name in ("KeyframeMeta", "CameraIn", "PoseIn", "MapStatus", "SubmapOut", "Problem", "TrajectoryPose"):
        props = SCHEMAS[name]["properties"]
        assert sum(1 for p in props.values() if p.get("examples")) >= len(props) // 2, name


def test_map_config_is_the_config_schema() -> None:
    config = SCHEMAS["MapCreate"]["properties"]["config"]
    assert list(refs(config)) == ["#/components/schemas/MapConfig"]
    mc = SCHEMAS["MapConfig"]
    assert set(mc["properties"]) == set(MapConfig.model_fields)
    assert mc["additionalProperties"] is False and not mc.get("required")  # every key optional, no others
    assert mc["properties"]["batch_size"]["default"] == 6 and mc["properties"]["batch_size"]["minimum"] == 2
    assert mc["properties"]["depth_source"]["enum"] == ["auto", "da3", "mvs", "uploaded"]


def test_the_server_validates_config_as_before(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url, timeout=30)
    r = c.post("/v1/maps", json={"name": "a", "config": {"batch_size": 4}})
    assert r.status_code == 201, r.text
    assert r.json()["config"] == MapConfig(batch_size=4).model_dump()  # omitted keys take their defaults
    assert c.post("/v1/maps", json={}).json()["config"] == MapConfig().model_dump()
    # the stored maps' and older clients' form of frame_scale_anchor is still read
    r = c.post("/v1/maps", json={"config": {"frame_scale_anchor": False}})
    assert r.status_code == 201 and r.json()["config"]["frame_scale_anchor"] == "none"
    assert_problem(c.post("/v1/maps", json={"config": {"batch_sise": 4}}), 422, "config.batch_sise")
    assert_problem(c.post("/v1/maps", json={"config": {"batch_size": 1}}), 422, "config.batch_size")
    assert_problem(c.post("/v1/maps", json={"config": {"overlap": 6}}), 422, "overlap")
    assert_problem(c.post("/v1/maps", json={"config": []}), 422, "config")


def check_problem_schema(body: dict[str, Any]) -> None:
    """``body`` fits the Problem component: only its properties, the required ones present, the types right."""
    props = SCHEMAS["Problem"]["properties"]
    assert set(body) <= set(props) and set(SCHEMAS["Problem"]["required"]) <= set(body), body
    assert isinstance(body["status"], int) and isinstance(body["title"], str) and isinstance(body["type"], str)
    assert body.get("detail") is None or isinstance(body["detail"], str)


def test_the_errors_the_server_sends_fit_the_problem_schema(live_server_factory) -> None:  # type: ignore[no-untyped-def]
    srv = live_server_factory(api_keys="t:key", max_part_bytes=20000)
    anon = httpx.Client(base_url=srv.url, timeout=30)
    c = httpx.Client(base_url=srv.url, timeout=30, headers={"Authorization": "Bearer key"})
    m = c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]
    assert upload(c, m, "kf-0", meta(0), jpeg(), depth=("d.png", depth_png(), "image/png")).status_code == 201
    answers = [
        (anon.get("/v1/maps"), 401),
        (c.get("/v1/maps/m-000000000000"), 404),
        (c.get("/v1/maps/bad%20id"), 422),
        (c.post("/v1/maps", json={"config": {"nope": 1}}), 422),
        (c.get("/v1/maps", params={"limit": 0}), 422),
        (upload(c, m, "kf-0", meta(0, timestamp=9.0), jpeg()), 409),
        (upload(c, m, "kf-1", meta(1, timestamp=-1.0), jpeg()), 422),
        (upload(c, m, "kf-2", meta(2), jpeg(640, 480)), 413),
        (c.put(f"/v1/maps/{m}/keyframes/kf-3", content=b"{}", headers={"Content-Type": "application/json"}), 415),
        (c.put(f"/v1/maps/{m}/trajectory", content=b"x", headers={"Content-Type": "image/png"}), 415),
        (c.put(f"/v1/maps/{m}/trajectory", json={"poses": [{"keyframe_id": "kf-9", "position": [0, 0, 0],
                                                            "orientation_xyzw": [0, 0, 0, 1]}]}), 422),
        (c.post(f"/v1/maps/{m}/submaps/sm-000009/retry"), 404),
    ]
    for r, status in answers:
        body = assert_problem(r, status)
        check_problem_schema(body)
        op = next(op for method, path, op in operations() if method == r.request.method.lower()
                  and re.fullmatch(re.sub(r"\{[^}]+\}", "[^/]+", path), r.request.url.path))
        assert str(status) in op["responses"], (op["operationId"], status)


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [v for k, v in attrs if k in ("src", "href") and v]


def test_docs_load_only_local_assets(live_server) -> None:  # type: ignore[no-untyped-def]
    c = httpx.Client(base_url=live_server.url, timeout=30)
    r = c.get("/docs")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "http://" not in r.text and "https://" not in r.text and "//" + "cdn" not in r.text
    parser = _Links()
    parser.feed(r.text)
    assert len(parser.urls) == 3, parser.urls  # the stylesheet, the icon, the script
    for url in parser.urls:
        assert url.startswith("/docs/assets/"), url
        asset = c.get(url)
        assert asset.status_code == 200 and len(asset.content) > 100, url
    js = c.get("/docs/assets/swagger-ui-bundle.js")
    assert js.headers["content-type"].split(";")[0] in ("text/javascript", "application/javascript")
    assert "SwaggerUIBundle" in js.text
    assert c.get("/docs/assets/swagger-ui.css").headers["content-type"].startswith("text/css")
    assert "url: '/openapi.json'" in r.text and '"validatorUrl": null' in r.text
    # Swagger UI 5 is the first to read OpenAPI 3.1, the version FastAPI writes
    assert DOC["openapi"].startswith("3.1") and int(version("swagger-ui-bundle-v2").split(".")[0]) >= 5
    assert c.get("/openapi.json").json() == DOC


@pytest.mark.slow  # a headless browser renders the page
@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed (scripts/setup --dev)")
def test_docs_render_offline_in_chromium(live_server, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Swagger UI draws every operation with every host but the loopback unresolvable."""
    cmd = [str(shutil.which("chromium")), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1",
           "--virtual-time-budget=15000", "--dump-dom", f"{live_server.url}/docs"]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=90, check=False).stdout
    assert dom.count('class="opblock ') == len(OPERATION_IDS), dom[-2000:]
    assert "Create a map" in dom and "Upload one posed keyframe" in dom


def test_head_on_the_ply_downloads(live_server) -> None:  # type: ignore[no-untyped-def]
    """HEAD answers with the headers of the GET (ETag, Content-Length of the whole file), no body, and 304 / 404
    like the GET (the mapped case is checked in test_api_run and test_generated_client)."""
    c = httpx.Client(base_url=live_server.url, timeout=60)
    m = c.post("/v1/maps", json={"config": SMALL_MAP}).json()["map_id"]
    url = f"/v1/maps/{m}/map.ply"
    head = c.head(url)
    get = c.get(url)
    assert head.status_code == get.status_code == 200 and head.content == b""
    assert head.headers["etag"] == get.headers["etag"]
    assert int(head.headers["content-length"]) == len(get.content) > 0
    assert head.headers["accept-ranges"] == "bytes"
    assert head.headers["content-disposition"] == get.headers["content-disposition"]
    assert head.headers["content-type"] == get.headers["content-type"]
    assert c.head(url, headers={"Range": "bytes=0-9"}).headers["content-length"] == head.headers["content-length"]
    r304 = c.head(url, headers={"If-None-Match": head.headers["etag"]})
    assert r304.status_code == 304 and r304.headers["etag"] == head.headers["etag"]
    assert c.head(url, params={"voxel_size": 0.05}).headers["etag"] != head.headers["etag"]
    for missing in ("/v1/maps/m-000000000000/map.ply", f"/v1/maps/{m}/submaps/sm-000000/points.ply"):
        r = c.head(missing)
        assert r.status_code == 404 and r.content == b""
    assert c.head(url, params={"voxel_size": -1}).status_code == 422


def test_unknown_settings_variables_are_named_with_their_close_match(caplog: pytest.LogCaptureFixture) -> None:
    env = {"SCARF_DATA_DIRR": "/tmp/x", "SCARF_REDIS": "redis://h", "scarf_max_queue": "3", "SCARF_ZZZ": "1",
           "SCARF_PORT": "8001", "scarf_port": "8001", "SCARF_TEST_REDIS_URL": "redis://h", "SCARF_API_KEY": "k",
           "PATH": "/bin", "DATA_DIRR": "x"}
    assert unknown_env_vars(env) == [("SCARF_DATA_DIRR", "SCARF_DATA_DIR"), ("SCARF_REDIS", "SCARF_REDIS_URL"),
                                     ("SCARF_ZZZ", None), ("scarf_max_queue", "SCARF_MAX_QUEUE_DEPTH")]
    with caplog.at_level(logging.WARNING, logger="scarf.config"):
        lines = warn_unknown_env(env)
    assert lines[0] == "SCARF_DATA_DIRR is not a scarf setting and is ignored; did you mean SCARF_DATA_DIR?"
    assert lines[2] == "SCARF_ZZZ is not a scarf setting and is ignored"
    assert [r.getMessage() for r in caplog.records] == lines
    assert unknown_env_vars({"SCARF_DATA_DIR": "x", "SCARF_API_KEYS_FILE": "f", "SCARF_WEIGHTS_DIR": "w"}) == []


def test_the_deployment_files_use_no_unknown_variable() -> None:
    root = Path(__file__).resolve().parents[2]
    names = {n for f in ("compose.yaml", "Dockerfile", "scripts/setup", "scripts/test", ".ci/run")
             if (root / f).exists() for n in re.findall(r"SCARF_[A-Z0-9_]+", (root / f).read_text())}
    assert {"SCARF_API_KEYS_FILE", "SCARF_WORKER_METRICS_PORT"} <= names
    assert unknown_env_vars(dict.fromkeys(names, "1")) == []


def test_serve_warns_at_start_up(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                 capfd: pytest.CaptureFixture[str]) -> None:
    import uvicorn

    served: list[object] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: served.append(app))
    monkeypatch.setenv("SCARF_EMBEDED_WORKERS", "2")
    monkeypatch.setenv("SCARF_DATA_DIR", str(tmp_path))
    assert cli.main(["serve", "--port", "8123"]) == 0 and served
    err = capfd.readouterr().err
    assert "SCARF_EMBEDED_WORKERS is not a scarf setting and is ignored; did you mean SCARF_EMBEDDED_WORKERS?" \
        in err
