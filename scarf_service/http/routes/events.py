"""Server-sent events: keyframe, submap, map, trajectory and error events of one map."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from scarf_service.http.deps import get_events, get_service, get_tenant, map_id_param
from scarf_service.jobs.events import EventBus
from scarf_service.jobs.service import MapService

router = APIRouter(prefix="/v1/maps/{map_id}", tags=["events"])
KEEPALIVE_S = 15.0


@router.get("/events", response_class=StreamingResponse, summary="Live events (text/event-stream)",
            operation_id="map_events",
            responses={200: {"description": "server-sent events: first a `map` event with the MapStatus, then "
                                            "`keyframe`, `submap`, `map`, `trajectory` and `error` events (JSON "
                                            "data) as they happen, and keep-alive comments",
                             "content": {"text/event-stream": {"schema": {"type": "string"}}}}})
async def events(request: Request, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                 svc: MapService = Depends(get_service), bus: EventBus = Depends(get_events)) -> StreamingResponse:
    status = await run_in_threadpool(svc.status, tenant, map_id)  # 404 before the stream starts
    q = bus.subscribe(tenant, map_id)

    async def stream() -> AsyncIterator[bytes]:
        try:
            yield f"event: map\ndata: {json.dumps(status.model_dump())}\n\n".encode()
            while True:
                if await request.is_disconnected():
                    break
                try:
                    msg = await asyncio.wait_for(q.get(), timeout=KEEPALIVE_S)
                except TimeoutError:
                    yield b": keep-alive\n\n"
                    continue
                yield f"id: {msg['id']}\nevent: {msg['event']}\ndata: {json.dumps(msg['data'])}\n\n".encode()
        finally:
            bus.unsubscribe(tenant, map_id, q)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
