"""FastAPI dependencies: settings, the map service, the authenticated tenant.

All ``async``: they do no I/O, and FastAPI would run a plain ``def`` dependency in a worker thread (a thread
hand-off per dependency per request)."""

from __future__ import annotations

import hmac

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException

from scarf_service.config import Settings
from scarf_service.jobs.events import EventBus
from scarf_service.jobs.service import MapService
from scarf_service.schemas import check_id

OPEN_TENANT = "default"
_bearer = HTTPBearer(auto_error=False, description="API key: `Authorization: Bearer <key>`")


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_service(request: Request) -> MapService:
    service: MapService = request.app.state.service
    return service


async def get_events(request: Request) -> EventBus:
    events: EventBus = request.app.state.events
    return events


async def get_tenant(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> str:
    """The tenant of the presented API key (constant-time comparison); open mode -> 'default'."""
    keys: dict[str, str] = request.app.state.tenant_keys
    if not keys:
        return OPEN_TENANT
    if creds is None or creds.scheme.lower() != "bearer" or not creds.credentials:
        raise HTTPException(401, "missing API key (Authorization: Bearer <key>)",
                            headers={"WWW-Authenticate": "Bearer"})
    presented = creds.credentials.encode()
    tenant = None
    for key, t in keys.items():  # compare against every key so timing does not reveal which matched
        if hmac.compare_digest(presented, key.encode()):
            tenant = t
    if tenant is None:
        raise HTTPException(401, "invalid API key", headers={"WWW-Authenticate": "Bearer"})
    return tenant


async def map_id_param(map_id: str = Path(..., description="the map's id (from POST /v1/maps)",
                                          examples=["m-3f2a9c1b7d4e"])) -> str:
    try:
        return check_id(map_id, "map_id")
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
