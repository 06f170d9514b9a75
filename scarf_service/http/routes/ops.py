"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

import threading
import time
from typing import Any

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from scarf_service import __version__
from scarf_service.compose import Components
from scarf_service.errors import ScarfError
from scarf_service.jobs.backends import weights_problems
from scarf_service.jobs.kinds import JOB_KINDS
from scarf_service.jobs.queue import JobQueue
from scarf_service.jobs.reconcile import Reconciler
from scarf_service.jobs.redis_queue import QueueUnavailableError
from scarf_service.metrics import JOBS_RUNNING, QUEUE_DEPTH, REGISTRY, SUBMAP_STATES, SUBMAPS
from scarf_service.schemas import Health, Readiness
from scarf_service.storage.repository import MapRepository

router = APIRouter(tags=["ops"])


@router.get("/healthz", summary="Liveness", operation_id="healthz", response_model=Health)
async def healthz() -> Health:
    return Health(status="ok", version=__version__)


@router.get("/readyz", summary="Readiness: storage writable with room, queue reachable, workers alive, model "
                                "weights present", operation_id="readyz", response_model=None,
            responses={200: {"model": Readiness, "description": "every check passed"},
                       503: {"description": "a check failed: a problem whose detail lists the failed checks, with "
                                            "the same fields as the ready answer"}})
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


@router.get("/metrics", summary="Prometheus metrics", response_class=Response, operation_id="metrics",
            responses={200: {"description": "the Prometheus text format",
                             "content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}}}})
async def metrics(request: Request) -> Response:
    await run_in_threadpool(queue_gauges, request.app.state.service.queue)
    counts = await run_in_threadpool(submap_counts, request.app.state.components.repo)
    for state, n in counts.items():
        SUBMAPS.labels(state=state).set(n)
    return Response(generate_latest(REGISTRY), media_type=CONTENT_TYPE_LATEST)


def queue_gauges(q: JobQueue) -> None:
    """Jobs queued per kind and running, into their gauges (a thread: Redis calls, retried while it is down).
    With the queue unreachable the gauges keep their last values and the rest of the metrics are still served:
    a scrape must not fail (or hold the event loop) just when an operator needs it."""
    try:
        pending = {k: q.pending(k) for k in JOB_KINDS}
        running = q.running()
    except QueueUnavailableError:
        return
    for k, n in pending.items():
        QUEUE_DEPTH.labels(kind=k).set(n)
    JOBS_RUNNING.set(running)


SUBMAP_COUNTS_TTL_S = 5.0  # scrapes closer together than this reuse the last count
_counts_lock = threading.Lock()
_counts_cache: dict[int, tuple[float, dict[str, int]]] = {}


def submap_counts(repo: MapRepository, ttl_s: float = SUBMAP_COUNTS_TTL_S) -> dict[str, int]:
    """Submaps of every stored map (all tenants) by state: one read of each map's state.json, at most every
    ``ttl_s`` per repository (concurrent scrapes wait for the one count)."""
    with _counts_lock:
        hit = _counts_cache.get(id(repo))
        if hit is not None and time.monotonic() - hit[0] < ttl_s:
            return hit[1]
        counts = dict.fromkeys(SUBMAP_STATES, 0)
        storage = repo.storage
        for tenant in repo.list_tenants():
            for map_id in storage.list(f"tenants/{tenant}/maps"):
                try:  # (state.json and its sealed segments: MapRepository)
                    submaps = repo.get_state(tenant, map_id).submaps
                except (OSError, ValueError, ScarfError):  # gone, being deleted, or not written yet
                    continue
                for sm in submaps.values():
                    if sm.state in counts:
                        counts[sm.state] += 1
        _counts_cache[id(repo)] = (time.monotonic(), counts)
        return counts
