"""The published contract in api/ must match the app (regenerate with `make openapi`)."""

from __future__ import annotations

import json
from pathlib import Path

from scarf_service.openapi import openapi_json

API = Path(__file__).resolve().parents[2] / "api" / "openapi.json"

ENDPOINTS = {
    ("post", "/v1/maps"), ("get", "/v1/maps"), ("get", "/v1/maps/{map_id}"), ("delete", "/v1/maps/{map_id}"),
    ("put", "/v1/maps/{map_id}/keyframes/{keyframe_id}"), ("get", "/v1/maps/{map_id}/keyframes/{keyframe_id}"),
    ("post", "/v1/maps/{map_id}/flush"), ("put", "/v1/maps/{map_id}/trajectory"),
    ("get", "/v1/maps/{map_id}/trajectory"), ("get", "/v1/maps/{map_id}/submaps"),
    ("get", "/v1/maps/{map_id}/submaps/{submap_id}/points.ply"), ("get", "/v1/maps/{map_id}/map.ply"),
    ("get", "/v1/maps/{map_id}/events"), ("get", "/healthz"), ("get", "/readyz"), ("get", "/metrics"),
}


def test_published_document_matches_the_app() -> None:
    current = openapi_json()
    assert API.exists(), "api/openapi.json is missing: run `make openapi`"
    assert json.loads(API.read_text()) == json.loads(current), "api/openapi.json drifted: run `make openapi`"


def test_contract_has_every_endpoint() -> None:
    doc = json.loads(openapi_json())
    have = {(m, p) for p, ops in doc["paths"].items() for m in ops}
    assert have >= ENDPOINTS, ENDPOINTS - have
    upload = doc["paths"]["/v1/maps/{map_id}/keyframes/{keyframe_id}"]["put"]
    assert "multipart/form-data" in upload["requestBody"]["content"]
