"""/v1/maps/{map_id}/keyframes/{keyframe_id}: multipart uploads and metadata."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import APIRouter, Depends, Path, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from fastapi.security import HTTPBearer
from pydantic import ValidationError

from scarf_service.config import Settings
from scarf_service.errors import InvalidInputError, dotted, validation_message
from scarf_service.http.deps import get_service, get_settings, get_tenant, map_id_param
from scarf_service.http.jsonbody import load_json
from scarf_service.http.multipart import Part, UnsupportedMediaError, parse_multipart
from scarf_service.io.images import (
    HEADER_PROBE_BYTES,
    UnsupportedFormatError,
    check_limits,
    header_size,
    sniff_format,
)
from scarf_service.jobs.events import EventBus
from scarf_service.jobs.service import MapService
from scarf_service.metrics import UPLOADS
from scarf_service.schemas import KeyframeDetail, KeyframeMeta, KeyframeOut, check_id

router = APIRouter(prefix="/v1/maps/{map_id}/keyframes", tags=["keyframes"])
_bearer = HTTPBearer(auto_error=False)  # the API key, as ``deps.get_tenant`` takes it

def _inlined(schema: dict[str, Any]) -> dict[str, Any]:
    """A pydantic JSON schema with its ``$defs`` references replaced by the definitions: the schema of a multipart
    part must stand alone (the document's components do not hold KeyframeMeta and its parts)."""
    defs = schema.pop("$defs", {})

    def sub(node: Any) -> Any:
        if isinstance(node, dict) and "$ref" in node:
            return sub(defs[node["$ref"].rsplit("/", 1)[-1]])
        if isinstance(node, dict):
            return {k: sub(v) for k, v in node.items()}
        return [sub(v) for v in node] if isinstance(node, list) else node

    out: dict[str, Any] = sub(schema)
    return out


_UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"encoding": {"meta": {"contentType": "application/json"}}, "schema": {
            "type": "object", "required": ["meta", "image"],
            "properties": {
                "meta": {**_inlined(KeyframeMeta.model_json_schema()),
                         "description": "JSON (KeyframeMeta): the keyframe's time, session, camera and pose"},
                "image": {"type": "string", "format": "binary", "description": "PNG or JPEG"},
                "depth": {"type": "string", "format": "binary",
                          "description": "16-bit PNG (meta.depth_scale units per metre, 0 = invalid) "
                                         "or float32 .npy metres"},
                "confidence": {"type": "string", "format": "binary", "description": "float32 .npy or 8/16-bit PNG"},
            }}}},
    },
    "responses": {"200": {"description": "the same keyframe again (idempotent), or a replacement (If-Match)",
                          "content": {"application/json": {"schema": {"$ref": "#/components/schemas/KeyframeOut"}}}},
                  "404": {"description": "no such map"},
                  "409": {"description": "the same id with different content (to replace a keyframe whose "
                                          "submaps failed, send it again with If-Match: its ETag)"},
                  "412": {"description": "If-Match does not match the stored keyframe's ETag"},
                  "429": {"description": "the tenant's keyframe limit is reached"},
                  "413": {"description": "a part over the byte limit, or an image over the pixel limit"},
                  "415": {"description": "not multipart, or a part of a type or format not accepted"},
                  "422": {"description": "bad metadata, ids, sizes or numbers"},
                  "507": {"description": "storage is full (or the tenant's byte limit is reached); nothing was "
                                          "stored"},
                  "503": {"description": "work queue full; see Retry-After"}},
}

OCTET = "application/octet-stream"
MAX_META_BYTES = 64 * 1024  # the meta part (a few hundred bytes in practice)
PART_TYPES: dict[str, set[str | None]] = {
    "meta": {None, "application/json", "text/plain"},
    "image": {None, "image/png", "image/jpeg", "image/jpg", "image/pjpeg", OCTET},
    "depth": {None, "image/png", OCTET, "application/x-npy", "application/npy"},
    "confidence": {None, "image/png", OCTET, "application/x-npy", "application/npy"},
}
PART_FORMATS = {"image": ("png", "jpeg"), "depth": ("png", "npy"), "confidence": ("png", "npy")}


def part_checker(max_pixels: int) -> Callable[[Part], bool]:
    """A multipart hook that refuses a part of the wrong content type (415) or file format (415), and an
    image, depth or confidence map over the pixel limits (413) from its header, while the part streams in."""

    def check(part: Part) -> bool:
        if not part.data and not part.complete:
            ctype = part.content_type.split(";")[0].strip().lower() if part.content_type else None
            if ctype not in PART_TYPES[part.name]:
                raise UnsupportedMediaError(f"part {part.name!r} has content type {ctype!r}; accepted: "
                                            f"{sorted(t for t in PART_TYPES[part.name] if t)}")
            return part.name == "meta"
        head = bytes(part.data[:HEADER_PROBE_BYTES])
        accepted = " or ".join(PART_FORMATS[part.name])
        if len(head) >= 8:
            try:
                fmt = sniff_format(head)
            except UnsupportedFormatError:
                raise UnsupportedFormatError(f"part {part.name!r} is not a {accepted} file") from None
            if fmt not in PART_FORMATS[part.name]:
                raise UnsupportedFormatError(f"part {part.name!r} is {fmt}; accepted: {accepted}")
        size = header_size(head)
        if size is None:
            if part.complete or len(part.data) >= HEADER_PROBE_BYTES:
                if len(head) < 8:
                    raise UnsupportedFormatError(f"part {part.name!r} is not a {accepted} file")
                raise InvalidInputError(f"part {part.name!r}: no readable image header")
            return False
        check_limits(*size, max_pixels, part.name)
        return True

    return check


def keyframe_id_path() -> Any:
    return Path(..., description="the keyframe's id, chosen by the client ([A-Za-z0-9._-]{1,128})",
                examples=["kf-000006"])


async def upload(request: Request) -> Response:
    """PUT keyframe, served without FastAPI's per-request machinery (dependency resolution, parameter models,
    response encoding): the same checks in the same order as the declared route below (the map id, the API key,
    the keyframe id, then the body), one thread hand-off for the service call and the event, the answer's JSON
    written by pydantic. This is every robot's upload; ``UploadRoute`` serves the route with it."""
    state = request.app.state
    map_id = await map_id_param(request.path_params["map_id"])
    tenant = await get_tenant(request, await _bearer(request))
    svc: MapService = state.service
    settings: Settings = state.settings
    keyframe_id = request.path_params["keyframe_id"]
    try:
        check_id(keyframe_id, "keyframe_id")
    except ValueError as e:
        raise InvalidInputError(str(e)) from None
    parts = await parse_multipart(request.headers.get("content-type", ""), request.stream(),
                                  {"meta", "image", "depth", "confidence"}, settings.max_part_bytes,
                                  4 * settings.max_part_bytes + 65536,
                                  inspect=part_checker(settings.max_image_pixels))
    for required in ("meta", "image"):
        if required not in parts:
            raise InvalidInputError(f"missing part {required!r}")
    raw_meta = load_json(bytes(parts["meta"].data), "meta", MAX_META_BYTES)
    try:
        meta = KeyframeMeta.model_validate(raw_meta)
    except ValidationError as e:
        raise InvalidInputError(validation_message(e.errors(), lambda loc: dotted(loc, "meta"))) from None
    opt = {k: bytes(parts[k].data) if k in parts else None for k in ("depth", "confidence")}
    if_match = request.headers.get("if-match")
    events: EventBus = state.events

    def store() -> tuple[bytes, bool]:
        """In a worker thread: the service call, then the event of a new keyframe (a Redis publish in the
        distributed mode: not on the event loop). Returns (the answer's JSON, created)."""
        if if_match:  # a documented overwrite of a keyframe whose submaps failed
            res = svc.replace_keyframe(tenant, map_id, keyframe_id, if_match, meta, bytes(parts["image"].data),
                                       opt["depth"], opt["confidence"])
        else:
            res = svc.add_keyframe(tenant, map_id, keyframe_id, meta, bytes(parts["image"].data), opt["depth"],
                                   opt["confidence"])
        if res.created:
            UPLOADS.labels(selected=str(res.out.selected).lower()).inc()
            events.publish({"tenant": tenant, "map_id": map_id, "event": "keyframe", "data": res.out.model_dump()})
        return res.out.model_dump_json().encode(), res.created

    body, created = await run_in_threadpool(store)
    status = 200 if if_match or not created else 201
    return Response(body, status_code=status, media_type="application/json",
                    headers={"Location": f"/v1/maps/{map_id}/keyframes/{keyframe_id}"})


class UploadRoute(APIRoute):
    """The declared PUT route (its signature and ``openapi_extra`` make the published contract) served by
    :func:`upload`."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        return upload


async def put_keyframe(request: Request, keyframe_id: str = keyframe_id_path(), map_id: str = Depends(map_id_param),
                       tenant: str = Depends(get_tenant), svc: MapService = Depends(get_service),
                       settings: Settings = Depends(get_settings)) -> Response:
    # the contract of PUT keyframe (parameters, security, answers; a docstring would become its description):
    # requests are served by ``upload``
    return await upload(request)


router.add_api_route("/{keyframe_id}", put_keyframe, methods=["PUT"], status_code=201, response_model=KeyframeOut,
                     openapi_extra=_UPLOAD_DOC, summary="Upload one posed keyframe", operation_id="put_keyframe",
                     route_class_override=UploadRoute)


@router.get("/{keyframe_id}", response_model=KeyframeDetail, summary="A keyframe's metadata and selection",
            operation_id="get_keyframe",
            responses={200: {"headers": {"ETag": {"description": "the keyframe's content hash (for If-Match)",
                                                  "schema": {"type": "string"}}}},
                       404: {"description": "no such map or keyframe"}})
async def get_keyframe(keyframe_id: str = keyframe_id_path(), map_id: str = Depends(map_id_param),
                       tenant: str = Depends(get_tenant), svc: MapService = Depends(get_service)) -> JSONResponse:
    rec = await run_in_threadpool(svc.get_keyframe, tenant, map_id, keyframe_id)
    body = KeyframeDetail.model_validate(rec.model_dump())
    return JSONResponse(body.model_dump(mode="json"), headers={"ETag": f'"{rec.content_hash}"'})
