"""Conditional and ranged downloads: ETag / If-None-Match (304), Range / If-Range (206, 416), Content-Length."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from typing import BinaryIO

from fastapi import Request
from fastapi.responses import Response, StreamingResponse

from scarf_service.http.errors import problem

CHUNK_BYTES = 1 << 20
_RANGE_RE = re.compile(r"^\s*bytes\s*=\s*(\d*)\s*-\s*(\d*)\s*$")


def etag_matches(header: str | None, etag: str) -> bool:
    """True when an If-None-Match header lists ``etag`` (weak comparison) or is ``*``."""
    if not header:
        return False
    if header.strip() == "*":
        return True
    return any(t.strip().removeprefix("W/") == etag for t in header.split(","))


def parse_range(header: str | None, size: int) -> tuple[int, int] | bool | None:
    """One ``bytes=`` range as (first, last) inclusive; None = no (usable) range, serve it all;
    False = unsatisfiable (416). Several ranges are answered with the whole body (allowed by RFC 9110)."""
    if not header or "," in header:
        return None
    m = _RANGE_RE.match(header)
    if m is None:
        return None
    a, b = m.groups()
    if not a and not b:
        return None
    if not a:  # the last b bytes
        n = int(b)
        if n == 0 or size == 0:
            return False
        return max(0, size - n), size - 1
    first = int(a)
    last = min(int(b), size - 1) if b else size - 1
    if first >= size or (b and int(b) < first):
        return False
    return first, last


def _not_modified(etag: str) -> Response:
    return Response(status_code=304, headers={"ETag": etag})


def _plan(request: Request, size: int, etag: str) -> tuple[int, int, int, dict[str, str]] | Response:
    """(status, first, last, headers), or the 304 / 416 response."""
    if etag_matches(request.headers.get("if-none-match"), etag):
        return _not_modified(etag)
    headers = {"ETag": etag, "Accept-Ranges": "bytes"}
    rng = parse_range(request.headers.get("range"), size)
    if_range = request.headers.get("if-range")
    if rng is not None and if_range is not None and if_range.strip() != etag:
        rng = None  # the client's copy is stale: send it all
    if rng is False:
        return problem(416, f"range {request.headers.get('range')!r} is outside the {size} bytes", request,
                       {"Content-Range": f"bytes */{size}", **headers})
    if rng is None or rng is True:  # (parse_range never answers True)
        return 200, 0, size - 1, headers
    first, last = rng
    headers["Content-Range"] = f"bytes {first}-{last}/{size}"
    return 206, first, last, headers


def head_download(request: Request, size: int, etag: str, media_type: str, filename: str) -> Response:
    """The answer to ``HEAD``: the headers a ``GET`` without Range would send (ETag, Content-Length of the whole
    file), no body; 304 when If-None-Match lists the ETag. (Range is defined for GET only: ignored here.)"""
    if etag_matches(request.headers.get("if-none-match"), etag):
        return _not_modified(etag)
    headers = {"ETag": etag, "Accept-Ranges": "bytes", "Content-Length": str(size),
               "Content-Disposition": f'attachment; filename="{filename}"'}
    return Response(status_code=200, media_type=media_type, headers=headers)


def bytes_download(request: Request, data: bytes, etag: str, media_type: str, filename: str) -> Response:
    """``data`` with ETag, Range and Content-Length handling."""
    plan = _plan(request, len(data), etag)
    if isinstance(plan, Response):
        return plan
    status, first, last, headers = plan
    headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    return Response(data[first:last + 1], status_code=status, media_type=media_type, headers=headers)


def _read(f: BinaryIO, first: int, last: int) -> Iterator[bytes]:
    try:
        f.seek(first)
        left = last - first + 1
        while left > 0:
            chunk = f.read(min(CHUNK_BYTES, left))
            if not chunk:
                break
            left -= len(chunk)
            yield chunk
    finally:
        f.close()


def file_download(request: Request, f: BinaryIO, etag: str, media_type: str, filename: str) -> Response:
    """An open file (the caller opened it, so a file replaced or deleted meanwhile is still read whole)."""
    size = os.fstat(f.fileno()).st_size
    plan = _plan(request, size, etag)
    if isinstance(plan, Response):
        f.close()
        return plan
    status, first, last, headers = plan
    headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    headers["Content-Length"] = str(max(0, last - first + 1))
    return StreamingResponse(_read(f, first, last), status_code=status, media_type=media_type, headers=headers)
