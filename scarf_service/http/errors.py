"""One place that maps domain errors to RFC 9457 problem+json responses."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from scarf_service.errors import (
    BackendUnavailableError,
    ConflictError,
    InvalidInputError,
    Loc,
    NotFoundError,
    ScarfError,
    StorageError,
    dotted,
    validation_message,
)
from scarf_service.http.multipart import PartTooLargeError, UnsupportedMediaError
from scarf_service.io.images import ImageTooLargeError, UnsupportedFormatError
from scarf_service.jobs.quotas import QuotaExceededError
from scarf_service.jobs.service import BackpressureError, PreconditionFailedError

log = logging.getLogger("scarf.http")
PROBLEM = "application/problem+json"

_TITLES = {400: "Bad Request", 401: "Unauthorized", 404: "Not Found", 405: "Method Not Allowed",
           409: "Conflict", 412: "Precondition Failed", 413: "Content Too Large", 415: "Unsupported Media Type",
           422: "Unprocessable Content", 429: "Too Many Requests", 503: "Service Unavailable",
           507: "Insufficient Storage", 500: "Internal Server Error"}


def problem(status: int, detail: str | None, request: Request | None = None,
            headers: dict[str, str] | None = None) -> JSONResponse:
    body = {"type": "about:blank", "title": _TITLES.get(status, "Error"), "status": status, "detail": detail}
    if request is not None:
        body["instance"] = request.url.path
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


def status_for(exc: Exception) -> int:
    if isinstance(exc, PartTooLargeError | ImageTooLargeError):
        return 413
    if isinstance(exc, UnsupportedMediaError | UnsupportedFormatError):
        return 415
    if isinstance(exc, NotFoundError):
        return 404
    if isinstance(exc, ConflictError):
        return 409
    if isinstance(exc, PreconditionFailedError):
        return 412
    if isinstance(exc, QuotaExceededError):
        return 429
    if isinstance(exc, InvalidInputError):
        return 422
    if isinstance(exc, BackpressureError):
        return 503
    if isinstance(exc, StorageError):
        return 507
    if isinstance(exc, BackendUnavailableError):
        return 503
    return 500


def install(app: FastAPI) -> None:
    @app.exception_handler(ScarfError)
    async def _scarf(request: Request, exc: ScarfError) -> JSONResponse:
        status = status_for(exc)
        retry_after = getattr(exc, "retry_after", None)  # back-pressure, an unreachable queue
        headers = {"Retry-After": str(retry_after)} if retry_after is not None and status == 503 else None
        return problem(status, str(exc), request, headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        def where(loc: Loc) -> str:
            return dotted([x for x in loc if x != "body"])

        return problem(422, validation_message(exc.errors(), where), request)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return problem(exc.status_code, str(exc.detail), request, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _any(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem(500, "internal error (see the server log with this request's id)", request)
