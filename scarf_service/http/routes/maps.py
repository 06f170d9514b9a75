"""/v1/maps: create, list, inspect, delete, flush."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from scarf_service.errors import InvalidInputError
from scarf_service.http.deps import get_service, get_tenant, map_id_param
from scarf_service.http.jsonbody import load_model, read_body
from scarf_service.jobs.service import DEFAULT_PAGE, MAX_PAGE, MapService
from scarf_service.schemas import FlushAccepted, MapCreate, MapStatus, ReconcileCounts

router = APIRouter(prefix="/v1/maps", tags=["maps"])

#: The largest POST /v1/maps body (a name and a config: a few KiB); read with this bound, not into memory whole.
MAX_CREATE_BYTES = 1024 * 1024
_CREATE_DOC = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": {"$ref": "#/components/schemas/MapCreate"}}}}}


async def read_map_create(request: Request) -> MapCreate:
    """The body as ``MapCreate``: at most MAX_CREATE_BYTES (413 beyond, counted while it streams), JSON that is not
    nested too deeply and has no numbers of thousands of digits (422), the model's checks (422)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype and ctype != "application/json" and not ctype.endswith("+json"):
        raise InvalidInputError(f"expected an application/json body, got {ctype}")
    return load_model(await read_body(request, MAX_CREATE_BYTES, "the map's body"), MapCreate, "body",
                      MAX_CREATE_BYTES)


@router.post("", status_code=201, response_model=MapStatus, summary="Create a map", operation_id="create_map",
             responses={201: {"headers": {"Location": {"description": "the new map's URL, /v1/maps/{map_id}",
                                                       "schema": {"type": "string"}}}},
                        413: {"description": f"the body exceeds {MAX_CREATE_BYTES} bytes"},
                        422: {"description": "a bad body: not JSON, an unknown key, a config value out of range"},
                        429: {"description": "the tenant's map limit is reached"},
                        507: {"description": "storage is nearly full; no map was created"}},
             openapi_extra=_CREATE_DOC)
async def create_map(request: Request, response: Response, tenant: str = Depends(get_tenant),
                     svc: MapService = Depends(get_service)) -> MapStatus:
    body = await read_map_create(request)
    rec = await run_in_threadpool(svc.create_map, tenant, body.name, body.config)
    response.headers["Location"] = f"/v1/maps/{rec.map_id}"
    return await run_in_threadpool(svc.status, tenant, rec.map_id)


@router.get("", response_model=list[MapStatus], summary="List this tenant's maps (paginated, oldest first)",
            operation_id="list_maps",
            responses={200: {"description": "the maps of this page, each without `config` unless "
                                            "`?include=config`",
                             "headers": {
                "Link": {"description": 'the next page: `<...?limit=N&cursor=C>; rel="next"` (absent on the last)',
                         "schema": {"type": "string"}},
                "X-Next-Cursor": {"description": "the cursor of the next page (absent on the last)",
                                  "schema": {"type": "string"}}}}})
async def list_maps(request: Request, tenant: str = Depends(get_tenant),
                    svc: MapService = Depends(get_service),
                    limit: int = Query(DEFAULT_PAGE, ge=1, le=MAX_PAGE, description="maps per page"),
                    cursor: str | None = Query(None, max_length=512,
                                               description="from the previous page's X-Next-Cursor or Link"),
                    include: list[Literal["config"]] = Query(
                        [], description="`config`: each map with its full engine configuration (left out by "
                                        "default: every MapConfig key of every map)")) -> Response:
    page, nxt = await run_in_threadpool(svc.list_maps, tenant, limit, cursor)
    headers: dict[str, str] = {}
    if nxt is not None:
        url = request.url.include_query_params(limit=limit, cursor=nxt)
        headers["Link"] = f'<{url.path}?{url.query}>; rel="next"'
        headers["X-Next-Cursor"] = nxt
    leave_out = None if "config" in include else {"config"}
    return JSONResponse([m.model_dump(mode="json", exclude=leave_out) for m in page], headers=headers)


@router.get("/{map_id}", response_model=MapStatus, summary="A map and its status", operation_id="get_map")
async def get_map(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                  svc: MapService = Depends(get_service)) -> MapStatus:
    return await run_in_threadpool(svc.status, tenant, map_id)


@router.delete("/{map_id}", status_code=204, summary="Delete a map and all its data", operation_id="delete_map")
async def delete_map(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                     svc: MapService = Depends(get_service)) -> Response:
    await run_in_threadpool(svc.delete_map, tenant, map_id)
    return Response(status_code=204)


@router.post("/{map_id}/reconcile", summary="Reconcile the map now: lost jobs re-enqueued, transient failures "
                                           "retried (also done every SCARF_RECONCILE_INTERVAL_S)",
             operation_id="reconcile_map", response_model=ReconcileCounts)
async def reconcile_map(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                        svc: MapService = Depends(get_service)) -> ReconcileCounts:
    return ReconcileCounts(await run_in_threadpool(svc.reconcile, tenant, map_id))


@router.post("/{map_id}/flush", status_code=202, response_model=FlushAccepted,
             summary="End of a run: the pending partial batch becomes a submap", operation_id="flush_map")
async def flush(map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                svc: MapService = Depends(get_service)) -> FlushAccepted:
    new = await run_in_threadpool(svc.flush, tenant, map_id)
    return FlushAccepted(submap_ids=new)
