"""Response middleware beyond the request context: gzip for JSON and text answers, and optional CORS.

``GzipJSONMiddleware`` is pure ASGI and touches only what it compresses: a response whose content type is
JSON (``application/json``, ``application/problem+json``) or ``text/plain`` (TUM trajectories, metrics),
sent in one body message of at least ``minimum_size`` bytes, to a client whose ``Accept-Encoding`` takes
gzip. Everything else passes through untouched: the file downloads (``application/octet-stream``, LAS,
their 206 / Range answers and ``Content-Length``), server-sent events, streamed bodies, requests that do
not take gzip. Per request that takes gzip it costs a scan of the response headers; bodies below the
minimum (the keyframe uploads' small JSON answers) are forwarded as they are.
"""

from __future__ import annotations

import gzip
from collections.abc import Iterable

from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from scarf_service.config import Settings

COMPRESSIBLE = (b"application/json", b"application/problem+json", b"text/plain")
"""Content types (before any ``;`` parameter) that are compressed."""
GZIP_LEVEL = 5
"""zlib level: most of level 9's ratio on JSON at a fraction of its CPU."""
#: Response headers a browser script may read under CORS (beyond the CORS-safelisted ones).
CORS_EXPOSE = ["ETag", "Content-Length", "Content-Range", "Accept-Ranges", "Content-Disposition", "Link",
               "X-Next-Cursor", "Retry-After", "Location", "X-Request-ID"]
#: Request headers a browser script may send under CORS.
CORS_ALLOW = ["Authorization", "Content-Type", "If-None-Match", "If-Match", "If-Range", "Range", "X-Request-ID"]


def _accepts_gzip(headers: Iterable[tuple[bytes, bytes]]) -> bool:
    """True when an ``Accept-Encoding`` header lists gzip (or ``*``) with a q-value above 0 (or none)."""
    for name, value in headers:
        if name == b"accept-encoding":
            for item in value.lower().split(b","):
                coding, _, params = item.partition(b";")
                if coding.strip() in (b"gzip", b"*"):
                    q = params.strip()
                    if not q.startswith(b"q="):
                        return True
                    try:
                        return float(q[2:]) > 0
                    except ValueError:
                        return False
    return False


def _compressible(headers: list[tuple[bytes, bytes]]) -> bool:
    ctype, encoded = b"", False
    for name, value in headers:
        if name == b"content-type":
            ctype = value.split(b";", 1)[0].strip().lower()
        elif name in (b"content-encoding", b"content-range"):
            encoded = True
    return not encoded and ctype in COMPRESSIBLE


class GzipJSONMiddleware:
    """gzip of single-message JSON and text responses of at least ``minimum_size`` bytes (see the module)."""

    def __init__(self, app: ASGIApp, minimum_size: int = 1024, level: int = GZIP_LEVEL) -> None:
        self.app = app
        self.minimum_size = minimum_size
        self.level = level

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _accepts_gzip(scope["headers"]):
            await self.app(scope, receive, send)
            return
        held: Message | None = None

        async def send_maybe_gzipped(message: Message) -> None:
            nonlocal held
            if message["type"] == "http.response.start":
                if message.get("status", 200) in (200, 201, 202) and _compressible(list(message.get("headers", []))):
                    held = message  # decided with the body
                    return
                await send(message)
                return
            if held is None or message["type"] != "http.response.body":
                await send(message)
                return
            start, held = held, None
            headers = [(k, v) for k, v in start.get("headers", []) if k != b"vary"]
            headers.append((b"vary", b"Accept-Encoding"))
            body = message.get("body", b"")
            if message.get("more_body", False) or len(body) < self.minimum_size:
                await send({**start, "headers": headers})
                await send(message)
                return
            packed = gzip.compress(body, compresslevel=self.level, mtime=0)
            headers = [(k, v) for k, v in headers if k != b"content-length"]
            headers += [(b"content-encoding", b"gzip"), (b"content-length", str(len(packed)).encode())]
            await send({**start, "headers": headers})
            await send({"type": "http.response.body", "body": packed})

        await self.app(scope, receive, send_maybe_gzipped)


def install(app: FastAPI, settings: Settings) -> None:
    """gzip (``SCARF_GZIP_MIN_BYTES``, 0 = off) and, when ``SCARF_CORS_ORIGINS`` is set, CORS (outermost, so that
    a preflight is answered before authentication)."""
    if settings.gzip_min_bytes > 0:
        app.add_middleware(GzipJSONMiddleware, minimum_size=settings.gzip_min_bytes)
    origins = settings.cors_list()
    if origins:
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "HEAD", "PUT", "POST",
                                                                                 "DELETE"],
                           allow_headers=CORS_ALLOW, expose_headers=CORS_EXPOSE, allow_credentials=False,
                           max_age=600)
