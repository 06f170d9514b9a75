"""Helpers of the REST API tests (tests/service/test_api_*.py): small keyframes and multipart uploads."""

from __future__ import annotations

import io
import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import numpy as np

from scarf_service.io.images import encode_depth_png, encode_jpeg, encode_png

SMALL_MAP = {"processing_resolution": 252, "keyframe_selection": "all", "batch_size": 4}
PROBLEM = "application/problem+json"


def meta(i: int = 0, w: int = 64, h: int = 48, **over: object) -> dict:
    """Keyframe metadata: a pinhole camera ``w x h`` moving 0.1 m along x per index."""
    m: dict = {"timestamp": 0.5 * i, "session": "default",
               "camera": {"model": "pinhole", "width": w, "height": h, "fx": 50.0, "fy": 50.0,
                          "cx": w / 2, "cy": h / 2},
               "pose": {"position": [0.1 * i, 0.0, 0.0], "orientation_xyzw": [0.0, 0.0, 0.0, 1.0]},
               "depth_scale": 1000}
    m.update(over)
    return m


def jpeg(w: int = 64, h: int = 48, seed: int = 0) -> bytes:
    return encode_jpeg(np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))


def png(w: int = 64, h: int = 48, seed: int = 0) -> bytes:
    return encode_png(np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))


def depth_png(w: int = 64, h: int = 48, metres: float = 2.0) -> bytes:
    return encode_depth_png(np.full((h, w), metres, np.float32))


def npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def upload(client: httpx.Client, map_id: str, kf: str, m: dict | str | bytes, image: bytes | None,
           image_type: str = "image/jpeg", **extra: tuple[str, bytes, str]) -> httpx.Response:
    """PUT one keyframe as multipart/form-data; ``extra`` adds parts (depth=..., confidence=...)."""
    body = m if isinstance(m, bytes) else (m if isinstance(m, str) else json.dumps(m)).encode()
    files: dict = {"meta": ("meta.json", body, "application/json")}
    if image is not None:
        files["image"] = ("image", image, image_type)
    files.update(extra)
    return client.put(f"/v1/maps/{map_id}/keyframes/{kf}", files=files)


def assert_problem(r: httpx.Response, status: int, *needles: str) -> dict:
    """``r`` is an RFC 9457 problem with ``status`` whose detail contains every needle."""
    assert r.status_code == status, (r.status_code, r.text[:500])
    assert r.headers["content-type"].startswith(PROBLEM), r.headers["content-type"]
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"], body
    for n in needles:
        assert n in (body["detail"] or ""), (n, body["detail"])
    return body


class Probe(list[float]):
    """The latencies (s) of a ``healthz_probe``, with the ``time.monotonic()`` at which each answer came."""

    def __init__(self) -> None:
        super().__init__()
        self.done_at: list[float] = []

    def answered_within(self, t0: float, t1: float) -> int:
        """How many probes were answered between ``t0`` and ``t1`` (monotonic s): a server whose event loop is
        blocked for that span answers at most the one in flight."""
        return sum(t0 <= t <= t1 for t in self.done_at)


@contextmanager
def healthz_probe(url: str, period_s: float = 0.02) -> Iterator[Probe]:
    """GET /healthz every ``period_s`` from a thread while the block runs; yields the list its latencies (s) go to
    (each answer must be 200; ``Probe``), filled until the block ends."""
    latencies = Probe()
    stop = threading.Event()

    def probe() -> None:
        with httpx.Client(base_url=url, timeout=60) as p:
            while not stop.is_set():
                t0 = time.monotonic()
                assert p.get("/healthz").status_code == 200
                latencies.done_at.append(time.monotonic())
                latencies.append(latencies.done_at[-1] - t0)
                time.sleep(period_s)

    th = threading.Thread(target=probe)
    th.start()
    time.sleep(0.2)
    try:
        yield latencies
    finally:
        stop.set()
        th.join()
