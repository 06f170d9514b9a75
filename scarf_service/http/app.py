"""The FastAPI application: the routers over the object graph of ``scarf_service.compose``."""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import swagger_ui_bundle
from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from scarf_service import __version__, compose, metrics
from scarf_service.config import Settings, get_settings
from scarf_service.errors import ConfigError
from scarf_service.http import contract, errors, response_middleware
from scarf_service.http.middleware import RequestContextMiddleware
from scarf_service.http.routes import events, keyframes, maps, ops, submaps, trajectory, viewer
from scarf_service.jobs.events import EventBus
from scarf_service.jobs.reconcile import Reconciler

log = logging.getLogger("scarf.http")
#: Swagger UI's files, from the installed swagger-ui-bundle-v2 package (served at DOCS_ASSETS: /docs works offline)
SWAGGER_UI = Path(swagger_ui_bundle.swagger_ui_path)
DOCS_ASSETS = "/docs/assets"

DESCRIPTION = """Dense, scale-consistent 3-D maps from posed keyframes (ScaRF).

Upload posed keyframes from a SLAM system, send corrected trajectories after loop closures, download
submaps and the fused map as binary PLY with normals (the fused map also as a mesh, LAS or LAZ). Poses
are camera-to-world, OpenCV axes, metres, quaternions `[qx, qy, qz, qw]`. Errors are
`application/problem+json` (RFC 9457)."""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    keys = settings.tenant_keys()
    bus = EventBus(settings.redis_url)
    parts = compose.build(settings, bus=bus, api=True)
    reconciler = Reconciler(parts.repo, parts.queue, settings.reconcile_interval_s,
                            min_free_bytes=settings.min_free_bytes)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # the modules and objects of start-up live as long as the process: keep them out of the collector's
        # full passes (tens of ms each, a pause of every request in flight)
        gc.collect()
        gc.freeze()
        if settings.embedded and settings.embedded_workers > 0:
            compose.start_workers(parts)
        # work implied by stored state but not queued (a crash, a lost queue) is enqueued again, at start-up and
        # then periodically; in a thread, so that the API answers at once
        reconciler.start()
        if not settings.embedded:
            metrics.watch_fleet(parts.queue)
            bus.start_relay()  # events of every worker and API process reach this process's SSE clients
        log.info("scarf %s serving (mode=%s, data_dir=%s)", __version__,
                 "embedded" if settings.embedded else "distributed", settings.data_dir)
        yield
        reconciler.stop()
        bus.stop()
        parts.queue.stop()

    app = FastAPI(title="scarf", version=__version__, description=DESCRIPTION, lifespan=lifespan,
                  openapi_url="/openapi.json", docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.service = parts.service
    app.state.components = parts
    app.state.reconciler = reconciler
    app.state.events = bus
    app.state.tenant_keys = keys
    errors.install(app)

    def openapi() -> dict[str, Any]:
        return contract.build(app)

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to customize the document

    app.add_middleware(RequestContextMiddleware)
    response_middleware.install(app, settings)  # gzip of JSON/text answers; CORS when SCARF_CORS_ORIGINS is set

    for r in (maps.router, keyframes.router, trajectory.router, submaps.router, events.router, ops.router,
              viewer.router):
        app.include_router(r)

    @app.get("/", include_in_schema=False)
    async def root() -> RedirectResponse:
        return RedirectResponse("/viewer")

    app.mount(DOCS_ASSETS, StaticFiles(directory=SWAGGER_UI), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="/openapi.json", title="scarf API",
                                   swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS}/favicon-32x32.png",
                                   swagger_ui_parameters={"validatorUrl": None})  # no badge from the internet

    return app


def check_bind(settings: Settings) -> None:
    """Refuse to serve without API keys on a non-loopback address."""
    if not settings.tenant_keys() and not settings.is_loopback():
        raise ConfigError(
            f"refusing to serve on {settings.host} without API keys: set SCARF_API_KEYS or SCARF_API_KEYS_FILE, "
            "or bind to a loopback address (127.0.0.1)")
