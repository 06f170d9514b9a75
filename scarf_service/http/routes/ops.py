"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from scarf_service import __version__
from scarf_service.jobs.kinds import JOB_KINDS
from scarf_service.metrics import JOBS_RUNNING, QUEUE_DEPTH, REGISTRY

router = APIRouter(tags=["ops"])


@router.get("/healthz", summary="Liveness")
async def healthz() -> dict[str, Any]:
    return {"status": "ok", "version": __version__}


@router.get("/readyz", summary="Readiness: storage and queue reachable")
async def readyz(request: Request) -> JSONResponse:
    svc = request.app.state.service
    checks = {}
    try:
        svc.repo.storage.put_bytes(".ready", b"ok")
        checks["storage"] = "ok"
    except Exception as e:
        checks["storage"] = f"error: {e}"
    checks["queue"] = "ok" if svc.queue.healthy() else "error: unreachable"
    ok = all(v == "ok" for v in checks.values())
    body = {"status": "ready" if ok else "not ready", "checks": checks}
    if ok:
        return JSONResponse(body)
    return JSONResponse({"type": "about:blank", "title": "Service Unavailable", "status": 503,
                         "detail": "; ".join(f"{k}: {v}" for k, v in checks.items() if v != "ok"),
                         "checks": checks}, status_code=503, media_type="application/problem+json")


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
async def metrics(request: Request) -> Response:
    q = request.app.state.service.queue
    for k in JOB_KINDS:
        QUEUE_DEPTH.labels(kind=k).set(q.pending(k))
    JOBS_RUNNING.set(q.running())
    return Response(generate_latest(REGISTRY), media_type=CONTENT_TYPE_LATEST)
