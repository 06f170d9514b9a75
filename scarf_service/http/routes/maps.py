"""/v1/maps: create, list, inspect, delete, flush."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from fastapi.concurrency import run_in_threadpool

from scarf_service.http.deps import get_service, get_tenant, map_id_param
from scarf_service.jobs.service import MapService
from scarf_service.schemas import FlushAccepted, MapCreate, MapStatus

router = APIRouter(prefix="/v1/maps", tags=["maps"])


@router.post("", status_code=201, response_model=MapStatus, summary="Create a map")
async def create_map(body: MapCreate, response: Response, tenant: str = Depends(get_tenant),
                     svc: MapService = Depends(get_service)) -> MapStatus:
    rec = await run_in_threadpool(svc.create_map, tenant, body.name, body.config)
    response.headers["Location"] = f"/v1/maps/{rec.map_id}"
    return await run_in_threadpool(svc.status, tenant, rec.map_id)


@router.get("", response_model=list[MapStatus], summary="List this tenant's maps")
async def list_maps(tenant: str = Depends(get_tenant), svc: MapService = Depends(get_service)) -> list[MapStatus]:
    return await run_in_threadpool(svc.list_maps, tenant)


@router.get("/{map_id}", response_model=MapStatus, summary="A map and its status")
async def get_map(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                  svc: MapService = Depends(get_service)) -> MapStatus:
    return await run_in_threadpool(svc.status, tenant, map_id)


@router.delete("/{map_id}", status_code=204, summary="Delete a map and all its data")
async def delete_map(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                     svc: MapService = Depends(get_service)) -> Response:
    await run_in_threadpool(svc.delete_map, tenant, map_id)
    return Response(status_code=204)


@router.post("/{map_id}/flush", status_code=202, response_model=FlushAccepted,
             summary="End of a run: the pending partial batch becomes a submap")
async def flush(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                svc: MapService = Depends(get_service)) -> FlushAccepted:
    new = await run_in_threadpool(svc.flush, tenant, map_id)
    return FlushAccepted(submap_ids=new)
