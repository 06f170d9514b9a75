"""The published contract: FastAPI's OpenAPI document, completed with what FastAPI cannot see.

FastAPI documents the models of parameters and ``response_model``s. What this module adds:

* the models that routes read by hand (``MapCreate``, ``TrajectoryUpdate``, the ``meta`` part's ``KeyframeMeta``)
  and ``MapConfig`` (``MapCreate.config`` is a ``$ref`` to it) as components, and ``Problem``;
* every error response an operation can give (``OPERATION_ERRORS``, from ``errors.status_for`` and each route),
  as ``application/problem+json`` with the ``Problem`` schema: the body the server sends (``errors.problem``),
  instead of FastAPI's ``HTTPValidationError``, which it never sends;
* the conditional and range headers of the downloads, the ``If-Match`` of a keyframe replacement;
* a description for each field that has none in its model (``FIELD_DOCS``).

``undocumented`` lists what still lacks a description; the contract test keeps it empty.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from scarf_service.http.errors import PROBLEM
from scarf_service.jobs import MapConfig
from scarf_service.schemas import KeyframeMeta, MapCreate, Problem, TrajectoryUpdate

REF = "#/components/schemas/{model}"
PROBLEM_REF = {"$ref": REF.format(model="Problem")}

#: Components that no route parameter or response model brings in.
EXTRA_MODELS: tuple[type[BaseModel], ...] = (MapConfig, MapCreate, TrajectoryUpdate, KeyframeMeta, Problem)

#: What each error status means, unless the route says more precisely (its own ``responses=``).
ERROR_TEXT: dict[int, str] = {
    401: "missing or invalid API key (only when the server has API keys)",
    404: "no such map (or it belongs to another tenant)",
    409: "conflicts with the stored state",
    412: "If-Match does not match",
    413: "the request body or a part of it is too large",
    415: "a content type or file format that is not accepted",
    416: "the range is outside the file",
    422: "the request is not valid (the detail names the field): a bad id in the path, a query parameter, a body "
         "that is not valid JSON or does not match its schema",
    429: "a limit of this tenant is reached",
    503: "the job queue is unreachable (distributed mode) or full; see Retry-After when present",
    507: "storage is full (or the tenant's byte limit is reached); nothing was stored",
}

#: Every operation and the error statuses it can answer with (see ``errors.status_for`` and the routes). A new
#: route must be added here: building the document fails otherwise.
OPERATION_ERRORS: dict[str, tuple[int, ...]] = {
    "create_map": (401, 413, 422, 429, 503, 507),
    "list_maps": (401, 422, 503),
    "get_map": (401, 404, 422, 503),
    "delete_map": (401, 404, 422),
    "reconcile_map": (401, 404, 422, 503),
    "flush_map": (401, 404, 422, 503),
    "put_keyframe": (401, 404, 409, 412, 413, 415, 422, 429, 503, 507),
    "get_keyframe": (401, 404, 422),
    "update_trajectory": (401, 404, 413, 415, 422, 503),
    "get_trajectory": (401, 404, 422, 503),
    "list_submaps": (401, 404, 422),
    "retry_submap": (401, 404, 409, 422, 503),
    "get_submap_ply": (401, 404, 416, 422, 503),
    "head_submap_ply": (401, 404, 422, 503),
    "get_map_ply": (401, 404, 416, 422, 503, 507),
    "head_map_ply": (401, 404, 422, 503, 507),
    "map_events": (401, 404, 422, 503),
    "healthz": (),
    "readyz": (503,),
    "metrics": (),
}

_RETRY_AFTER = {"description": "seconds to wait before sending the request again", "schema": {"type": "integer"}}
_WWW_AUTHENTICATE = {"description": "`Bearer`", "schema": {"type": "string"}}
_ERROR_HEADERS = {401: {"WWW-Authenticate": _WWW_AUTHENTICATE}, 503: {"Retry-After": _RETRY_AFTER}}


def _header(name: str, description: str) -> dict[str, Any]:
    return {"name": name, "in": "header", "required": False, "description": description,
            "schema": {"type": "string"}}


_IF_NONE_MATCH = _header("If-None-Match", "an ETag of a copy the client has: 304 without a body when it is current")
#: Request headers the routes read by hand.
HEADER_PARAMS: dict[str, list[dict[str, Any]]] = {
    "put_keyframe": [_header("If-Match", "the stored keyframe's ETag: replace a keyframe whose submaps failed "
                                         "(412 when it does not match)")],
    "get_map_ply": [_IF_NONE_MATCH,
                    _header("Range", "one byte range, `bytes=first-[last]` or `bytes=-suffix` (206); several "
                                     "ranges get the whole file"),
                    _header("If-Range", "an ETag: the Range applies only while the file still has it")],
}
HEADER_PARAMS["get_submap_ply"] = HEADER_PARAMS["get_map_ply"]
HEADER_PARAMS["head_map_ply"] = HEADER_PARAMS["head_submap_ply"] = [_IF_NONE_MATCH]

_ETAG = {"description": "the version of this file (changes when the map or submap changes)",
         "schema": {"type": "string"}}
_LENGTH = {"description": "the size of the body (bytes)", "schema": {"type": "integer"}}
#: Response headers of the downloads (200, 206) and of a 304.
DOWNLOAD_HEADERS = {"ETag": _ETAG, "Content-Length": _LENGTH,
                    "Accept-Ranges": {"description": "`bytes`", "schema": {"type": "string"}},
                    "Content-Disposition": {"description": "`attachment; filename=...`", "schema": {"type": "string"}}}

#: Descriptions of fields whose model has none (the engine's MapConfig documents most of its own).
FIELD_DOCS: dict[str, dict[str, str]] = {
    "MapConfig": {
        "depth_source": "where depth comes from: 'da3' (Depth Anything 3, needs its weights), 'mvs' (classical "
                        "plane-sweep stereo over the batch), 'uploaded' (the depth parts of the uploads), 'auto' "
                        "(uploaded depth when a batch has it, else DA3 when available, else mvs)",
        "matcher": "feature matcher between frames: 'sift' (OpenCV) or 'lightglue' (DISK + LightGlue, needs its "
                   "weights)",
        "keyframe_selection": "'adaptive' (translation threshold that grows with the scene depth), 'fixed' (tau_t, "
                              "tau_r_deg, min_dt as given) or 'all' (every uploaded frame is a keyframe)",
        "frame_scale_opt": "optimize a scale factor per frame within each submap",
        "submap_scale_opt": "optimize a scale factor per submap across overlaps and loop closures",
        "point_fusion": "fuse points seen by neighbouring frames (fewer, averaged points)",
    },
}


def _operations(doc: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, ops in doc.get("paths", {}).items():
        for method, op in ops.items():
            yield path, method, op


def _add_models(doc: dict[str, Any], models: tuple[type[BaseModel], ...]) -> None:
    _, top = models_json_schema([(m, "validation") for m in models], ref_template=REF)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for name, schema in top.get("$defs", {}).items():
        if name in schemas and schemas[name] != schema:
            raise RuntimeError(f"two different schemas are named {name!r} in the contract")
        schemas[name] = schema


def _complete_errors(op: dict[str, Any], method: str) -> None:
    op_id = op["operationId"]
    if op_id not in OPERATION_ERRORS:
        raise RuntimeError(f"operation {op_id!r} is not in http/contract.py OPERATION_ERRORS")
    responses: dict[str, Any] = op.setdefault("responses", {})
    declared = {int(code) for code in responses if code.isdigit() and int(code) >= 400}
    for status in sorted(declared - set(OPERATION_ERRORS[op_id])):
        if status != 422:  # (FastAPI adds a 422 to every operation with parameters)
            raise RuntimeError(f"operation {op_id!r} documents {status} but OPERATION_ERRORS does not list it")
        del responses[str(status)]
    for status in OPERATION_ERRORS[op_id]:
        resp = responses.setdefault(str(status), {})
        if not resp.get("description") or resp.get("description") == "Validation Error":
            resp["description"] = ERROR_TEXT[status]
        if method == "head":  # no body; the status and headers say it all
            resp.pop("content", None)
        else:
            resp["content"] = {PROBLEM: {"schema": PROBLEM_REF}}
        if status in _ERROR_HEADERS:
            resp["headers"] = {**_ERROR_HEADERS[status], **resp.get("headers", {})}
    codes = sorted(responses, key=lambda c: (not c.isdigit(), c))
    op["responses"] = {c: responses[c] for c in codes}


def _complete_downloads(op: dict[str, Any]) -> None:
    for code in ("200", "206", "304"):
        if code in op["responses"]:
            resp = op["responses"][code]
            headers = {"ETag": _ETAG} if code == "304" else DOWNLOAD_HEADERS
            resp["headers"] = {**headers, **resp.get("headers", {})}


def _fill_field_docs(doc: dict[str, Any]) -> None:
    for model, fields in FIELD_DOCS.items():
        props = doc["components"]["schemas"][model]["properties"]
        for name, text in fields.items():
            props[name].setdefault("description", text)


def build(app: FastAPI) -> dict[str, Any]:
    """The complete document of ``app`` (cached on it, as FastAPI's own ``app.openapi`` does)."""
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes,
                      openapi_version=app.openapi_version)
    _add_models(doc, EXTRA_MODELS)
    for _path, method, op in _operations(doc):
        op_id = op["operationId"]
        _complete_errors(op, method)
        if op_id.endswith("_ply"):
            _complete_downloads(op)
        if op_id in HEADER_PARAMS:
            op["parameters"] = [*op.get("parameters", []), *HEADER_PARAMS[op_id]]
    schemas = doc["components"]["schemas"]
    for name in ("HTTPValidationError", "ValidationError"):  # FastAPI's 422 body, which this server never sends
        schemas.pop(name, None)
    _fill_field_docs(doc)
    doc["components"]["schemas"] = dict(sorted(schemas.items()))
    app.openapi_schema = doc
    return doc


def undocumented(doc: dict[str, Any]) -> list[str]:
    """``Schema.field`` of every component property without a description, and ``operation parameter`` of
    every parameter without one."""
    out = [f"{name}.{prop}" for name, schema in doc.get("components", {}).get("schemas", {}).items()
           for prop, sub in schema.get("properties", {}).items() if not sub.get("description")]
    out += [f"{op.get('operationId')} {p.get('name')}" for _, _, op in _operations(doc)
            for p in op.get("parameters", []) if not p.get("description")]
    return out
