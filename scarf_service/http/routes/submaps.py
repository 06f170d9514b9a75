"""Submap listing and point-cloud downloads: binary little-endian PLY with normals; the fused map also as a
Poisson mesh, LAS or LAZ (``?format=``)."""

from __future__ import annotations

import os
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from scarf_service.errors import NotFoundError
from scarf_service.http.deps import get_service, get_tenant, map_id_param
from scarf_service.http.downloads import bytes_download, etag_matches, file_download, head_download
from scarf_service.io.ply import CONFIDENCE_MEANING
from scarf_service.jobs.fused import (
    DEFAULT_CONFIDENCE_PERCENTILE,
    DEFAULT_VOXEL_SIZE,
    PLY_LAYOUT,
    ExportFormat,
)
from scarf_service.jobs.service import MapService
from scarf_service.schemas import SubmapOut

router = APIRouter(prefix="/v1/maps/{map_id}", tags=["submaps"])
PLY = "application/octet-stream"
#: Content type and file-name suffix of each format of the fused map.
MEDIA: dict[str, tuple[str, str]] = {"ply": (PLY, ".ply"), "mesh": (PLY, "-mesh.ply"),
                                     "las": ("application/vnd.las", ".las"), "laz": ("application/vnd.laszip", ".laz")}
_FILE = {"schema": {"type": "string", "format": "binary"}}
_BINARY = {PLY: _FILE}
_ANY_FORMAT = {media: _FILE for media, _ in MEDIA.values()}
PLY_TEXT = ("binary little-endian PLY: x y z float32 (metres, SLAM world frame), nx ny nz float32 (unit normals "
            "oriented toward the cameras that saw the point), red green blue uchar, confidence float32: "
            f"{CONFIDENCE_MEANING}. Header comments: map id, versions, frame, units")
_PLY_DOC: dict[int | str, dict[str, Any]] = {
    200: {"content": _BINARY, "description": PLY_TEXT},
    206: {"content": _BINARY, "description": "partial content (Range)"},
    304: {"description": "not modified (ETag)"},
    404: {"description": "no such map or submap, or the submap has no points yet"},
    416: {"description": "the range is outside the file"}}
_HEAD_DOC: dict[int | str, dict[str, Any]] = {
    200: {"description": "the headers of the download (ETag, Content-Length of the whole file), no body"},
    304: {"description": "not modified (ETag)"},
    404: {"description": "no such map or submap, or the submap has no points yet"}}


def submap_id_path() -> Any:
    return Path(..., description="the submap's id (from GET .../submaps)", examples=["sm-000001"])


@router.get("/submaps", response_model=list[SubmapOut], summary="The map's submaps", operation_id="list_submaps")
async def list_submaps(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                       svc: MapService = Depends(get_service)) -> list[SubmapOut]:
    return await run_in_threadpool(svc.submaps, tenant, map_id)


@router.post("/submaps/{submap_id}/retry", status_code=202, response_model=SubmapOut,
             summary="Retry a failed submap (back to pending, its job enqueued)", operation_id="retry_submap",
             responses={404: {"description": "no such map or submap"},
                        409: {"description": "the submap has not failed"}})
async def retry_submap(submap_id: str = submap_id_path(), map_id: str = Depends(map_id_param),
                       tenant: str = Depends(get_tenant), svc: MapService = Depends(get_service)) -> SubmapOut:
    return await run_in_threadpool(svc.retry_submap, tenant, map_id, submap_id)


async def _submap_etag(svc: MapService, tenant: str, map_id: str, submap_id: str) -> str:
    subs = await run_in_threadpool(svc.submaps, tenant, map_id)
    st = await run_in_threadpool(svc.status, tenant, map_id)
    rec = next((s for s in subs if s.submap_id == submap_id), None)
    if rec is None:
        raise NotFoundError(f"submap {submap_id!r} not found")
    return f'"{map_id}-{submap_id}-v{rec.version}-t{st.trajectory_version}-s{rec.scale:.9g}-{PLY_LAYOUT}"'


@router.get("/submaps/{submap_id}/points.ply", responses=_PLY_DOC, response_class=Response,
            summary="One submap in the world frame", operation_id="get_submap_ply")
async def submap_points(request: Request, submap_id: str = submap_id_path(), map_id: str = Depends(map_id_param),
                        tenant: str = Depends(get_tenant), svc: MapService = Depends(get_service)) -> Response:
    etag = await _submap_etag(svc, tenant, map_id, submap_id)
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers={"ETag": etag})
    data = await run_in_threadpool(svc.submap_ply, tenant, map_id, submap_id)
    return bytes_download(request, data, etag, PLY, f"{map_id}-{submap_id}.ply")


@router.head("/submaps/{submap_id}/points.ply", responses=_HEAD_DOC, response_class=Response,
             summary="One submap's ETag and size, without the body", operation_id="head_submap_ply")
async def head_submap_points(request: Request, submap_id: str = submap_id_path(),
                             map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                             svc: MapService = Depends(get_service)) -> Response:
    etag = await _submap_etag(svc, tenant, map_id, submap_id)
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers={"ETag": etag})
    data = await run_in_threadpool(svc.submap_ply, tenant, map_id, submap_id)
    return head_download(request, len(data), etag, PLY, f"{map_id}-{submap_id}.ply")


def voxel_size_query() -> Any:
    return Query(DEFAULT_VOXEL_SIZE, ge=0, le=10, description="voxel size in metres (0 = none)")


def percentile_query() -> Any:
    return Query(DEFAULT_CONFIDENCE_PERCENTILE, ge=0, lt=100,
                 description="points below this percentile of confidence are left out")


def format_query() -> Any:
    return Query("ply", alias="format",
                 description="`ply` (default): the points (see the 200 response); `mesh`: a triangle mesh, binary "
                             "PLY (x y z, nx ny nz, red green blue; faces), screened Poisson reconstruction of the "
                             "oriented points (at most 1 M points, octree depth 8; surfaces nobody saw trimmed); "
                             "`las`: LAS 1.4 point format 7 (RGB) with extra dimensions confidence, normal_x, "
                             "normal_y, normal_z (float32), no CRS (the SLAM world frame, metres); `laz`: the same, "
                             "compressed (LAZ). Each is built once per map version and cached")


_MAP_DOC: dict[int | str, dict[str, Any]] = {
    **_PLY_DOC,
    200: {"content": _ANY_FORMAT, "description": f"by `format`: {PLY_TEXT}; or a PLY mesh, LAS, LAZ"},
    206: {"content": _ANY_FORMAT, "description": "partial content (Range)"}}


async def _fused(svc: MapService, tenant: str, map_id: str, voxel_size: float, confidence_percentile: float,
                 fmt: ExportFormat) -> tuple[str, int, str]:
    """(storage key, map version, ETag) of the fused map in ``fmt``, built when not cached."""
    key, version = await run_in_threadpool(svc.export_map, tenant, map_id, fmt, voxel_size or None,
                                           confidence_percentile)
    suffix = "" if fmt == "ply" else f"-{fmt}"
    return key, version, f'"{map_id}-v{version}-vox{voxel_size:g}-p{confidence_percentile:g}-{PLY_LAYOUT}{suffix}"'


FusedResponder = Callable[[str, int, str], Awaitable[Response]]  # (storage key, map version, ETag) -> response


async def _serve_fused(request: Request, svc: MapService, tenant: str, map_id: str, voxel_size: float,
                       confidence_percentile: float, fmt: ExportFormat, respond: FusedResponder) -> Response:
    """The fused map's response from ``respond``, or 304 for a matching If-None-Match. When a newer version
    replaced the cached file between assembling and reading it (``respond`` raises FileNotFoundError), the newer
    one is taken (three tries)."""
    for attempt in range(3):
        key, version, etag = await _fused(svc, tenant, map_id, voxel_size, confidence_percentile, fmt)
        if etag_matches(request.headers.get("if-none-match"), etag):
            return Response(status_code=304, headers={"ETag": etag})
        try:
            return await respond(key, version, etag)
        except FileNotFoundError:
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


def _filename(map_id: str, version: int, fmt: ExportFormat) -> str:
    return f"{map_id}-v{version}{MEDIA[fmt][1]}"


@router.get("/map.ply", responses=_MAP_DOC, response_class=Response,
            summary="The fused global map (PLY points; `format`: a mesh, LAS, LAZ)", operation_id="get_map_ply")
async def map_ply(request: Request, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                  svc: MapService = Depends(get_service), voxel_size: float = voxel_size_query(),
                  confidence_percentile: float = percentile_query(),
                  fmt: ExportFormat = format_query()) -> Response:
    async def body(key: str, version: int, etag: str) -> Response:
        media, name = MEDIA[fmt][0], _filename(map_id, version, fmt)
        path = svc.repo.storage.local_path(key)
        if path is None:  # a storage without local files
            data = await run_in_threadpool(svc.repo.storage.get_bytes, key)
            return bytes_download(request, data, etag, media, name)
        f = await run_in_threadpool(open, path, "rb")  # held open: a newer version replacing it is not seen
        return file_download(request, f, etag, media, name)

    return await _serve_fused(request, svc, tenant, map_id, voxel_size, confidence_percentile, fmt, body)


@router.head("/map.ply", responses=_HEAD_DOC, response_class=Response,
             summary="The fused map's ETag and size, without the body (builds it when not cached)",
             operation_id="head_map_ply")
async def head_map_ply(request: Request, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                       svc: MapService = Depends(get_service), voxel_size: float = voxel_size_query(),
                       confidence_percentile: float = percentile_query(),
                       fmt: ExportFormat = format_query()) -> Response:
    async def headers(key: str, version: int, etag: str) -> Response:
        path = svc.repo.storage.local_path(key)
        if path is None:
            size = len(await run_in_threadpool(svc.repo.storage.get_bytes, key))
        else:
            size = (await run_in_threadpool(os.stat, path)).st_size
        return head_download(request, size, etag, MEDIA[fmt][0], _filename(map_id, version, fmt))

    return await _serve_fused(request, svc, tenant, map_id, voxel_size, confidence_percentile, fmt, headers)
