"""Server-sent events: keyframe, submap, map, trajectory and error events of one map."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Depends, Header, Request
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
                                            "data) as they happen, and keep-alive comments. Every event but the "
                                            "first has an `id`; a client that reconnects with `Last-Event-ID` gets "
                                            "the kept events newer than it (the latest 512 of the map), then the "
                                            "live ones",
                             "content": {"text/event-stream": {"schema": {"type": "string"}}}}})
async def events(request: Request, map_id: str = Depends(map_id_param), tenant: str = Depends(get_tenant),
                 svc: MapService = Depends(get_service), bus: EventBus = Depends(get_events),
                 last_event_id: str | None = Header(None, alias="Last-Event-ID", examples=["1766040000000042"],
                                                    description="the `id` of the last event received: the "
                                                                "stream resumes after it")) -> StreamingResponse:
    status = await run_in_threadpool(svc.status, tenant, map_id)  # 404 before the stream starts
    after = _event_id(last_event_id)
    q, missed = bus.subscribe(tenant, map_id, after)

    async def stream() -> AsyncIterator[bytes]:
        try:
            yield f"event: map\ndata: {json.dumps(status.model_dump())}\n\n".encode()
            for msg in missed:
                yield _frame(msg)
            while True:
                if await request.is_disconnected():
                    break
                try:
                    msg = await asyncio.wait_for(q.get(), timeout=KEEPALIVE_S)
                except TimeoutError:
                    yield b": keep-alive\n\n"
                    continue
                yield _frame(msg)  # newer than ``missed``: subscribe took both under one lock
        finally:
            bus.unsubscribe(tenant, map_id, q)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


def _event_id(header: str | None) -> int | None:
    """A Last-Event-ID as sent back by a client (ours are integers); anything else resumes nothing."""
    if header is None:
        return None
    try:
        return int(header.strip())
    except ValueError:
        return None


def _frame(msg: dict[str, Any]) -> bytes:
    return f"id: {msg['id']}\nevent: {msg['event']}\ndata: {json.dumps(msg['data'])}\n\n".encode()
