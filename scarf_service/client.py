"""A small HTTP client for the scarf API (used by `scarf replay`, `scarf demo` and the tests)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from scarf_service.datasets.base import FrameRecord
from scarf_service.errors import ScarfError
from scarf_service.geometry.se3 import pose_to_quat_t
from scarf_service.io.images import encode_depth_png, encode_jpeg, encode_png


class ApiError(ScarfError):
    def __init__(self, response: httpx.Response) -> None:
        try:
            detail = response.json().get("detail")
        except (ValueError, AttributeError):
            detail = response.text[:300]
        super().__init__(f"{response.request.method} {response.request.url.path} -> {response.status_code}: {detail}")
        self.status_code = response.status_code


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

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout)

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
        out: dict[str, Any] = self._json(self.http.post("/v1/maps", json={"name": name, "config": config or {}}))
        return out

    def map_status(self, map_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(self.http.get(f"/v1/maps/{map_id}"))
        return out

    def upload(self, map_id: str, frame: FrameRecord, **kw: Any) -> dict[str, Any]:
        parts = keyframe_parts(frame, **kw)
        for attempt in range(20):
            r = self.http.put(f"/v1/maps/{map_id}/keyframes/{frame.keyframe_id}", files=parts)
            if r.status_code == 503:  # backpressure: wait as told, never drop a keyframe
                time.sleep(float(r.headers.get("Retry-After", "1")) * (1 if attempt < 5 else 2))
                continue
            out: dict[str, Any] = self._json(r)
            return out
        raise ApiError(r)

    def flush(self, map_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._json(self.http.post(f"/v1/maps/{map_id}/flush"))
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

    def download_map(self, map_id: str, path: Path, voxel_size: float = 0.02) -> int:
        r = self._ok(self.http.get(f"/v1/maps/{map_id}/map.ply", params={"voxel_size": voxel_size}))
        path.write_bytes(r.content)
        return len(r.content)

    def trajectory_tum(self, map_id: str) -> str:
        return self._ok(self.http.get(f"/v1/maps/{map_id}/trajectory", headers={"Accept": "text/plain"})).text

    def submaps(self, map_id: str) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = self._json(self.http.get(f"/v1/maps/{map_id}/submaps"))
        return out

    def put_trajectory(self, map_id: str, poses: dict[str, np.ndarray],
                       loops: Sequence[tuple[str, str]] = ()) -> int:
        body: dict[str, list[dict[str, Any]]] = {"poses": [], "loop_closures": [{"a": a, "b": b} for a, b in loops]}
        for kf, T in poses.items():
            q, t = pose_to_quat_t(T)
            body["poses"].append({"keyframe_id": kf, "position": t.tolist(), "orientation_xyzw": q.tolist()})
        return int(self._json(self.http.put(f"/v1/maps/{map_id}/trajectory", json=body))["trajectory_version"])
