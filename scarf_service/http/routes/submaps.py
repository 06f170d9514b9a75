"""Submap listing and point-cloud downloads (binary little-endian PLY)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from scarf_service.errors import NotFoundError
from scarf_service.http.deps import get_service, get_tenant, map_id_param
from scarf_service.http.downloads import bytes_download, etag_matches, file_download
from scarf_service.jobs.fused import DEFAULT_CONFIDENCE_PERCENTILE, DEFAULT_VOXEL_SIZE
from scarf_service.jobs.service import MapService
from scarf_service.schemas import SubmapOut

router = APIRouter(prefix="/v1/maps/{map_id}", tags=["submaps"])
PLY = "application/octet-stream"
_PLY_DOC: dict[int | str, dict[str, Any]] = {
            200: {"content": {PLY: {}}, "description": "binary little-endian PLY: x y z float32, red green "
                                                       "blue uchar, confidence float32"},
            304: {"description": "not modified (ETag)"}, 206: {"description": "partial content (Range)"},
            404: {"description": "no such map or submap, or the submap has no points yet"},
            416: {"description": "the range is outside the file"}}


@router.get("/submaps", response_model=list[SubmapOut], summary="The map's submaps")
async def list_submaps(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                       svc: MapService = Depends(get_service)) -> list[SubmapOut]:
    return await run_in_threadpool(svc.submaps, tenant, map_id)


@router.post("/submaps/{submap_id}/retry", status_code=202, response_model=SubmapOut,
             summary="Retry a failed submap (back to pending, its job enqueued)",
             responses={404: {"description": "no such map or submap"},
                        409: {"description": "the submap has not failed"}})
async def retry_submap(submap_id: str, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                       svc: MapService = Depends(get_service)) -> SubmapOut:
    return await run_in_threadpool(svc.retry_submap, tenant, map_id, submap_id)


@router.get("/submaps/{submap_id}/points.ply", responses=_PLY_DOC, response_class=Response,
            summary="One submap in the world frame")
async def submap_points(request: Request, submap_id: str, map_id: str = Depends(map_id_param),
                        tenant: str = Depends(get_tenant), svc: MapService = Depends(get_service)) -> Response:
    subs = await run_in_threadpool(svc.submaps, tenant, map_id)
    st = await run_in_threadpool(svc.status, tenant, map_id)
    rec = next((s for s in subs if s.submap_id == submap_id), None)
    if rec is None:
        raise NotFoundError(f"submap {submap_id!r} not found")
    etag = f'"{map_id}-{submap_id}-v{rec.version}-t{st.trajectory_version}-s{rec.scale:.9g}"'
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers={"ETag": etag})
    data = await run_in_threadpool(svc.submap_ply, tenant, map_id, submap_id)
    return bytes_download(request, data, etag, PLY, f"{map_id}-{submap_id}.ply")


@router.get("/map.ply", responses=_PLY_DOC, response_class=Response, summary="The fused global map")
async def map_ply(request: Request, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                  svc: MapService = Depends(get_service),
                  voxel_size: float = Query(DEFAULT_VOXEL_SIZE, ge=0, le=10,
                                            description="voxel size in metres (0 = none)"),
                  confidence_percentile: float = Query(DEFAULT_CONFIDENCE_PERCENTILE, ge=0, lt=100)) -> Response:
    for attempt in range(3):
        key, version = await run_in_threadpool(svc.fused_map, tenant, map_id, voxel_size or None,
                                               confidence_percentile)
        etag = f'"{map_id}-v{version}-vox{voxel_size:g}-p{confidence_percentile:g}"'
        if etag_matches(request.headers.get("if-none-match"), etag):
            return Response(status_code=304, headers={"ETag": etag})
        path = svc.repo.storage.local_path(key)
        try:
            if path is None:  # a storage without local files
                data = await run_in_threadpool(svc.repo.storage.get_bytes, key)
                return bytes_download(request, data, etag, PLY, f"{map_id}-v{version}.ply")
            f = await run_in_threadpool(open, path, "rb")  # held open: a newer version replacing it is not seen
        except FileNotFoundError:
            if attempt == 2:
                raise
            continue  # a newer version replaced this one between assembling and opening: take that one
        return file_download(request, f, etag, PLY, f"{map_id}-v{version}.ply")
    raise AssertionError("unreachable")
