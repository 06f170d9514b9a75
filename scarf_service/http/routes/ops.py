"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from scarf_service import __version__
from scarf_service.compose import Components
from scarf_service.jobs.backends import weights_problems
from scarf_service.jobs.kinds import JOB_KINDS
from scarf_service.jobs.reconcile import Reconciler
from scarf_service.metrics import JOBS_RUNNING, QUEUE_DEPTH, REGISTRY

router = APIRouter(tags=["ops"])


@router.get("/healthz", summary="Liveness")
async def healthz() -> dict[str, Any]:
    return {"status": "ok", "version": __version__}


@router.get("/readyz", summary="Readiness: storage writable with room, queue reachable, workers alive, model "
                                "weights present")
async def readyz(request: Request) -> JSONResponse:
    checks, info = await run_in_threadpool(readiness, request.app.state.components, request.app.state.reconciler)
    if all(v == "ok" for v in checks.values()):
        return JSONResponse({"status": "ready", "checks": checks, **info})
    return JSONResponse({"type": "about:blank", "title": "Service Unavailable", "status": 503,
                         "detail": "; ".join(f"{k}: {v}" for k, v in checks.items() if v != "ok"),
                         "checks": checks, **info}, status_code=503, media_type="application/problem+json")


def readiness(parts: Components, reconciler: Reconciler) -> tuple[dict[str, str], dict[str, Any]]:
    """The readiness checks ("ok" or "error: why") and what else an operator wants to see (free bytes, live
    workers, the last reconciliation pass)."""
    settings = parts.settings
    storage = parts.repo.storage
    checks: dict[str, str] = {}
    info: dict[str, Any] = {}
    try:
        storage.put_bytes(".ready", b"ok")
        free = storage.free_bytes()
        info["free_bytes"] = free
        checks["storage"] = "ok" if free >= settings.min_free_bytes else \
            f"error: {free} bytes free, below SCARF_MIN_FREE_BYTES ({settings.min_free_bytes})"
    except Exception as e:
        checks["storage"] = f"error: {e}"
    checks["queue"] = "ok" if parts.queue.healthy() else "error: unreachable"
    if checks["queue"] == "ok":
        try:
            if settings.embedded:
                n = parts.queue.live_workers()
                info["workers"] = n
                if settings.embedded_workers > 0:
                    checks["workers"] = "ok" if n > 0 else "error: no embedded worker thread is alive"
            else:
                from scarf_service.jobs.redis_queue import RedisQueue  # distributed mode only

                n = parts.queue.live_workers(settings.worker_stale_s) if isinstance(parts.queue, RedisQueue) \
                    else parts.queue.live_workers()
                info["workers"] = n
                checks["workers"] = "ok" if n > 0 else \
                    f"error: no worker heartbeat in the last {settings.worker_stale_s:g} s (start `scarf worker`)"
        except Exception as e:
            checks["workers"] = f"error: {e}"
    checks.update(weights_problems(settings))
    last = reconciler.last
    if last is not None:
        info["reconciliation"] = {"at": last.at, "counts": last.counts, "error": last.error}
    return checks, info


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
async def metrics(request: Request) -> Response:
    q = request.app.state.service.queue
    for k in JOB_KINDS:
        QUEUE_DEPTH.labels(kind=k).set(q.pending(k))
    JOBS_RUNNING.set(q.running())
    return Response(generate_latest(REGISTRY), media_type=CONTENT_TYPE_LATEST)
