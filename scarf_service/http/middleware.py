"""Request context as a plain ASGI middleware: a request id on every request (taken from ``X-Request-ID``
or generated) for the logs and the response, Prometheus metrics, one log line per request.

Plain ASGI rather than ``BaseHTTPMiddleware``: no extra task and body stream per request, which matters
for the upload rate a single API process sustains."""

from __future__ import annotations

import logging
import time
import uuid
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from scarf_service.logs import request_id_var
from scarf_service.metrics import HTTP_LATENCY, HTTP_REQUESTS

log = logging.getLogger("scarf.http")
QUIET_PATHS = ("/healthz", "/metrics")
#: (method, route, status) -> the request counter's and latency histogram's series: bounded by the app's routes
_series: dict[tuple[str, str, int], tuple[Any, Any]] = {}


class RequestContextMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = ""
        for k, v in scope.get("headers", ()):
            if k == b"x-request-id":
                rid = v.decode("latin-1")[:64]
                break
        rid = rid or uuid.uuid4().hex[:16]
        token = request_id_var.set(rid)
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", ()), (b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            dt = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", "unmatched")
            key = (scope["method"], route, status)
            series = _series.get(key)
            if series is None:  # (labels() validates and locks: once per method, route and status)
                series = _series[key] = (HTTP_REQUESTS.labels(key[0], route, str(status)),
                                         HTTP_LATENCY.labels(key[0], route))
            series[0].inc()
            series[1].observe(dt)
            if route not in QUIET_PATHS:
                log.info("%s %s %d %.1f ms", scope["method"], scope["path"], status, dt * 1e3)
            request_id_var.reset(token)
