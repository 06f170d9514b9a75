"""The map viewer: one HTML page and its own small JavaScript modules (WebGL2), served from the package."""

from __future__ import annotations

from pathlib import Path as FsPath

from fastapi import APIRouter, Path
from fastapi.responses import HTMLResponse, Response

from scarf_service.errors import NotFoundError

router = APIRouter(include_in_schema=False)
STATIC = FsPath(__file__).parent.parent / "static"
#: the viewer's files and their content types (an allow-list: nothing else under static/ is served)
ASSETS = {
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
    "gl.js": "text/javascript; charset=utf-8",
    "ply.js": "text/javascript; charset=utf-8",
    "sse.js": "text/javascript; charset=utf-8",
}
NO_CACHE = {"Cache-Control": "no-cache"}  # revalidated on every load: a new release is seen at once


@router.get("/viewer")
async def viewer_page() -> HTMLResponse:
    return HTMLResponse((STATIC / "viewer.html").read_text(encoding="utf-8"), headers=NO_CACHE)


@router.get("/viewer/{asset}")
async def viewer_asset(asset: str = Path(..., max_length=64)) -> Response:
    media_type = ASSETS.get(asset)
    if media_type is None:
        raise NotFoundError(f"no viewer file {asset!r}")
    return Response((STATIC / asset).read_bytes(), media_type=media_type, headers=NO_CACHE)
