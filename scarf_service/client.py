"""A small HTTP client for the scarf API (used by `scarf replay`, `scarf demo` and the tests)."""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from scarf_service.datasets.base import FrameRecord
from scarf_service.errors import ScarfError
from scarf_service.geometry.se3 import pose_to_quat_t
from scarf_service.io.images import encode_depth_png, encode_jpeg, encode_png


class ApiError(ScarfError):
    """A 4xx/5xx answer; ``detail`` is the problem+json ``detail`` (or the start of the body)."""

    def __init__(self, response: httpx.Response) -> None:
        try:
            detail = response.json().get("detail")
        except (ValueError, AttributeError):
            detail = response.text[:300]
        super().__init__(f"{response.request.method} {response.request.url.path} -> {response.status_code}: {detail}")
        self.status_code = response.status_code
        self.detail = str(detail) if detail is not None else response.reason_phrase


_NEXT_LINK = re.compile(r'<([^>]*)>\s*;\s*rel="?next"?')


def keyframe_parts(frame: FrameRecord, *, jpeg: bool = True, with_depth: bool = True,
                   depth_scale: float = 1000.0) -> dict[str, tuple[str, bytes, str]]:
    """The multipart parts of one upload: meta (JSON), image (JPEG/PNG), optional depth (16-bit PNG)."""
    q, t = pose_to_quat_t(frame.T_world_cam)
    meta = {"timestamp": frame.timestamp, "session": frame.session, "camera": frame.camera.to_dict(),
            "pose": {"position": t.tolist(), "orientation_xyzw": q.tolist()}, "depth_scale": depth_scale}
    parts = {
        "meta": ("meta.json", json.dumps(meta).encode(), "application/json"),
        "image": ("image.jpg", encode_jpeg(frame.image), "image/jpeg") if jpeg
        else ("image.png", encode_png(frame.image), "image/png"),
    }
    if with_depth and frame.depth is not None:
        parts["depth"] = ("depth.png", encode_depth_png(frame.depth, depth_scale), "image/png")
    return parts


class ScarfClient:
    """Thin wrapper over httpx with problem+json errors raised as ApiError."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0,
                 on_throttle: Callable[[int, float], None] | None = None) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.base_url = base_url.rstrip("/")
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)
        self.on_throttle = on_throttle  # called with (status, seconds) before waiting out a 503/429

    def _send(self, method: str, url: str, **kw: Any) -> httpx.Response:
        """One request. Transport failures stay httpx errors (callers such as the reliability tests retry on
        ``httpx.TransportError``); the CLI turns them into one-line messages."""
        return self.http.request(method, url, **kw)

    def close(self) -> None:
        self.http.close()

    def _ok(self, r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            raise ApiError(r)
        return r

    def _json(self, r: httpx.Response) -> Any:
        """The JSON body of a successful response (ApiError otherwise)."""
        return self._ok(r).json()

    def create_map(self, name: str | None = None, config: dict[str, Any] | None = None) -> dict[str, Any]:
        out: dict[str, Any] = self._json(self._send("POST", "/v1/maps", json={"name": name, "config": config or {}}))
        return out

    def map_status(self, map_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(self._send("GET", f"/v1/maps/{map_id}"))
        return out

    def upload(self, map_id: str, frame: FrameRecord, **kw: Any) -> dict[str, Any]:
        parts = keyframe_parts(frame, **kw)
        return self.put_keyframe(map_id, frame.keyframe_id, parts)[1]

    def put_keyframe(self, map_id: str, keyframe_id: str, parts: dict[str, tuple[str, bytes, str]],
                     max_attempts: int = 20) -> tuple[int, dict[str, Any]]:
        """PUT one keyframe: (status, body), 201 new or 200 already there with the same content. A 503 or 429
        with Retry-After (backpressure) is waited out as told and sent again: a keyframe is never dropped."""
        for attempt in range(max_attempts):
            r = self._send("PUT", f"/v1/maps/{map_id}/keyframes/{keyframe_id}", files=parts)
            if r.status_code == 503 or (r.status_code == 429 and "Retry-After" in r.headers):
                wait = _retry_after(r) * (1 if attempt < 5 else 2)
                if self.on_throttle:
                    self.on_throttle(r.status_code, wait)
                time.sleep(wait)
                continue
            out: dict[str, Any] = self._json(r)
            return r.status_code, out
        raise ApiError(r)

    def list_maps(self, page_size: int = 100) -> Iterator[dict[str, Any]]:
        """Every map of the tenant, following the ``Link: <...>; rel="next"`` pages."""
        url: str | None = f"/v1/maps?limit={page_size}"
        while url is not None:
            r = self._ok(self._send("GET", url))
            yield from r.json()
            m = _NEXT_LINK.search(r.headers.get("Link", ""))
            url = m.group(1) if m else None

    def find_map(self, name: str) -> dict[str, Any] | None:
        """The newest map called ``name`` (None when there is none)."""
        found = [m for m in self.list_maps() if m.get("name") == name]
        return max(found, key=lambda m: m.get("created_at", 0.0)) if found else None

    def flush(self, map_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(self._send("POST", f"/v1/maps/{map_id}/flush"))
        return out

    def wait_idle(self, map_id: str, timeout: float = 600.0, poll: float = 0.5,
                  progress: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        t_end = time.monotonic() + timeout
        while True:
            st = self.map_status(map_id)
            if progress:
                progress(st)
            if st["idle"]:
                return st
            if time.monotonic() > t_end:
                raise TimeoutError(f"map {map_id} not idle after {timeout:.0f} s: {st['submaps']}")
            time.sleep(poll)

    def download_map(self, map_id: str, path: Path, voxel_size: float = 0.02,
                     progress: Callable[[int, int], None] | None = None) -> int:
        """Stream the fused map to ``path`` (see ``download``)."""
        return self.download(f"/v1/maps/{map_id}/map.ply", path, params={"voxel_size": voxel_size},
                             progress=progress)

    def download(self, url: str, path: Path, params: dict[str, Any] | None = None,
                 progress: Callable[[int, int], None] | None = None) -> int:
        """Stream ``url`` into ``path.part`` and rename it to ``path`` when complete (a reader never sees half a
        file). A ``.part`` left by an interrupted download is continued with ``Range`` + ``If-Range`` (its ETag is
        kept in ``path.part.etag``); the server answers 200 instead of 206 when the file changed meanwhile, and
        the download starts over. Returns the size of the file."""
        path = Path(path)
        part = path.with_name(path.name + ".part")
        etag_file = path.with_name(path.name + ".part.etag")
        have = part.stat().st_size if part.exists() else 0
        etag = etag_file.read_text().strip() if etag_file.exists() else ""
        headers = {"Range": f"bytes={have}-", "If-Range": etag} if have and etag else {}
        with self.http.stream("GET", url, params=params, headers=headers) as r:
            if r.status_code != 416:
                self._ok_stream(r)
                return self._write_stream(r, part, etag_file, path, have, progress)
            r.read()  # 416: the .part is longer than the current file; start over
        with self.http.stream("GET", url, params=params) as r:
            self._ok_stream(r)
            return self._write_stream(r, part, etag_file, path, 0, progress)

    def _ok_stream(self, r: httpx.Response) -> None:
        if r.status_code >= 400:
            r.read()
            raise ApiError(r)

    @staticmethod
    def _write_stream(r: httpx.Response, part: Path, etag_file: Path, path: Path, have: int,
                      progress: Callable[[int, int], None] | None) -> int:
        resumed = r.status_code == 206
        done = have if resumed else 0
        total = done + int(r.headers.get("Content-Length", "0"))
        if r.headers.get("ETag"):
            etag_file.write_text(r.headers["ETag"])
        with open(part, "ab" if resumed else "wb") as f:
            for chunk in r.iter_bytes(1 << 20):
                f.write(chunk)
                done += len(chunk)
                if progress:
                    progress(done, total)
            f.flush()
            os.fsync(f.fileno())
        os.replace(part, path)
        etag_file.unlink(missing_ok=True)
        return done

    def trajectory_tum(self, map_id: str) -> str:
        return self._ok(self._send("GET", f"/v1/maps/{map_id}/trajectory", headers={"Accept": "text/plain"})).text

    def submaps(self, map_id: str) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = self._json(self._send("GET", f"/v1/maps/{map_id}/submaps"))
        return out

    def put_trajectory(self, map_id: str, poses: dict[str, np.ndarray],
                       loops: Sequence[tuple[str, str]] = ()) -> int:
        body: dict[str, list[dict[str, Any]]] = {"poses": [], "loop_closures": [{"a": a, "b": b} for a, b in loops]}
        for kf, T in poses.items():
            q, t = pose_to_quat_t(T)
            body["poses"].append({"keyframe_id": kf, "position": t.tolist(), "orientation_xyzw": q.tolist()})
        return int(self._json(self._send("PUT", f"/v1/maps/{map_id}/trajectory", json=body))["trajectory_version"])

    def put_trajectory_file(self, map_id: str, path: Path) -> int:
        """Send a trajectory file as it is: ``.json`` as JSON (``{"poses": [...], "loop_closures": [...]}``),
        anything else as TUM text lines. Returns the trajectory version."""
        path = Path(path)
        ctype = "application/json" if path.suffix.lower() == ".json" else "text/plain"
        r = self._send("PUT", f"/v1/maps/{map_id}/trajectory", content=path.read_bytes(),
                       headers={"Content-Type": ctype})
        return int(self._json(r)["trajectory_version"])


def _retry_after(r: httpx.Response, default: float = 1.0) -> float:
    """Seconds from a Retry-After header (delta-seconds; an HTTP date or garbage falls back to ``default``)."""
    try:
        return max(0.0, float(r.headers.get("Retry-After", default)))
    except ValueError:
        return default
