"""The Python client of the scarf API (used by `scarf replay`, `scarf demo`, the tests, and robots' uploaders).

It needs only httpx, numpy, pydantic and Pillow (``pip install 'scarf-service[client]'``): nothing here imports
torch, OpenCV, Open3D, GTSAM or the server (``tests/service/test_client_light.py`` checks it).

Requests are retried with exponential back-off and jitter (``RetryPolicy``): connection failures (a request that
never reached the server) and 429/503 answers (not processed) for every method — as ``Retry-After`` says when
given (backpressure, up to ``throttle_attempts``), else with the back-off — and other transport errors and 5xx
answers for idempotent requests only (GET, HEAD, DELETE, and the keyframe PUT, whose re-send is answered 200).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np

from scarf_service.errors import ScarfError
from scarf_service.geometry.se3 import pose_to_quat_t
from scarf_service.io.images import encode_depth_png, encode_jpeg, encode_png
from scarf_service.schemas import FlushAccepted, KeyframeOut, MapStatus, SubmapOut, Trajectory

if TYPE_CHECKING:
    from scarf_service.datasets.base import FrameRecord

IDEMPOTENT_METHODS = frozenset({"GET", "HEAD", "OPTIONS", "DELETE"})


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
        self.retry_after = _retry_after(response, None)


_NEXT_LINK = re.compile(r'<([^>]*)>\s*;\s*rel="?next"?')


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long to retry. Delays grow as ``backoff * 2**k`` up to ``max_backoff`` seconds, each
    drawn uniformly from its upper half (jitter: a fleet that lost the server together does not come back in
    step). ``Retry-After`` of a 429/503 is waited exactly as given."""

    attempts: int = 4            # tries of one request in all, for connection errors and 5xx
    throttle_attempts: int = 20  # tries while the server answers 429/503 (backpressure: worth waiting out)
    backoff: float = 0.25        # s, the first delay
    max_backoff: float = 8.0     # s, the longest delay without Retry-After

    def delay(self, retry: int, rng: random.Random) -> float:
        """Seconds before retry number ``retry`` (0 = the first)."""
        top = min(self.max_backoff, self.backoff * 2.0 ** retry)
        return top / 2 + rng.uniform(0.0, top / 2)


NO_RETRY = RetryPolicy(attempts=1, throttle_attempts=1)


@dataclass(frozen=True)
class Event:
    """One server-sent event: ``id`` (``None`` for the snapshot sent on connect), its name and its JSON data."""

    event: str
    data: dict[str, Any]
    id: str | None = None


@dataclass
class EventSubscription:
    """The events of one map, reconnecting after a dropped stream or a 5xx/429 (with the client's back-off, for as
    long as it takes) with ``Last-Event-ID``: the server then sends a fresh ``map`` snapshot and only the newer
    events. A 4xx ends it with ApiError. Iterate it; ``close()`` (from any thread) ends it."""

    client: ScarfClient
    map_id: str
    last_event_id: str | None = None
    reconnect: bool = True
    read_timeout: float = 60.0
    reconnects: int = 0
    _closed: threading.Event = field(default_factory=threading.Event)
    _response: httpx.Response | None = None

    def close(self) -> None:
        self._closed.set()
        r = self._response
        if r is not None:
            with contextlib.suppress(Exception):  # closing from another thread while it reads: it ends either way
                r.close()

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def __iter__(self) -> Iterator[Event]:
        retry = 0
        rng = random.Random()
        while not self.closed:
            headers = {"Accept": "text/event-stream"}
            if self.last_event_id is not None:
                headers["Last-Event-ID"] = self.last_event_id
            try:
                timeout = httpx.Timeout(self.client.http.timeout.connect, read=self.read_timeout)
                with self.client.http.stream("GET", f"/v1/maps/{self.map_id}/events", headers=headers,
                                             timeout=timeout) as r:
                    if r.status_code >= 400:
                        r.read()
                        raise ApiError(r)
                    self._response = r
                    retry = 0
                    for ev in parse_sse(r.iter_lines()):
                        if ev.id is not None:
                            self.last_event_id = ev.id
                        yield ev
                        if self.closed:
                            return
            except (httpx.TransportError, httpx.StreamError):  # dropped (or closed by close())
                if self.closed:
                    return
                if not self.reconnect:
                    raise
            except ApiError as e:  # 4xx (no such map, a bad key) ends it; an unavailable server is waited for
                if self.closed:
                    return
                if not self.reconnect or (e.status_code < 500 and e.status_code != 429):
                    raise
            finally:
                self._response = None
            if self.closed or not self.reconnect:
                return
            self.reconnects += 1
            self._closed.wait(self.client.retry.delay(retry, rng))
            retry += 1


def parse_sse(lines: Iterator[str]) -> Iterator[Event]:
    """Events of a ``text/event-stream`` (the WHATWG rules: ``event:``, ``data:`` lines joined by newlines,
    ``id:``, comments, a blank line ends an event); data that is not a JSON object is given as ``{"text": ...}``."""
    name: str = "message"
    ev_id: str | None = None
    data: list[str] = []
    for line in lines:
        if not line:
            if data:
                text = "\n".join(data)
                try:
                    body = json.loads(text)
                except ValueError:
                    body = None
                yield Event(name, body if isinstance(body, dict) else {"text": text}, ev_id)
            name, data, ev_id = "message", [], None
            continue
        if line.startswith(":"):
            continue
        key, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if key == "event":
            name = value
        elif key == "data":
            data.append(value)
        elif key == "id" and "\0" not in value:
            ev_id = value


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
    """The scarf API over httpx: problem+json errors raised as ApiError, requests retried by ``retry``.

    ``on_throttle(status, seconds)`` is called before waiting out a 429/503 (``scarf replay`` prints it);
    ``on_retry(reason, seconds)`` before any other retry. Methods return JSON as dicts; those named ``get_*``
    return the schemas' models (``scarf_service.schemas``)."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0,
                 on_throttle: Callable[[int, float], None] | None = None, retry: RetryPolicy | None = None,
                 on_retry: Callable[[str, float], None] | None = None, seed: int | None = None) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.base_url = base_url.rstrip("/")
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)
        self.on_throttle = on_throttle
        self.on_retry = on_retry
        self.retry = retry or RetryPolicy()
        self._rng = random.Random(seed)

    def _send(self, method: str, url: str, *, idempotent: bool | None = None, policy: RetryPolicy | None = None,
              **kw: Any) -> httpx.Response:
        """One request with retries (see the module docstring). ``idempotent`` defaults to the method's
        semantics; after the last try the transport error is raised or the last answer returned."""
        policy = policy or self.retry
        idem = method.upper() in IDEMPOTENT_METHODS if idempotent is None else idempotent
        failures = throttles = 0
        while True:
            try:
                r = self.http.request(method, url, **kw)
            except httpx.TransportError as e:
                never_sent = isinstance(e, httpx.ConnectError | httpx.ConnectTimeout)
                failures += 1
                if not (never_sent or idem) or failures >= policy.attempts:
                    raise
                self._pause(f"{type(e).__name__}", policy.delay(failures - 1, self._rng))
                continue
            hinted = _retry_after(r, None)
            if r.status_code in (429, 503) and hinted is not None:  # backpressure: the server says when
                throttles += 1
                if throttles >= policy.throttle_attempts:
                    return r
                if self.on_throttle:
                    self.on_throttle(r.status_code, hinted)
                time.sleep(hinted)
                continue
            if r.status_code in (429, 503):  # not processed, but no hint: the back-off, a few times
                failures += 1
                if failures >= policy.attempts:
                    return r
                wait = policy.delay(failures - 1, self._rng)
                if self.on_throttle:
                    self.on_throttle(r.status_code, wait)
                time.sleep(wait)
                continue
            if r.status_code >= 500 and idem:
                failures += 1
                if failures >= policy.attempts:
                    return r
                self._pause(f"{r.status_code}", policy.delay(failures - 1, self._rng))
                continue
            return r

    def _pause(self, reason: str, seconds: float) -> None:
        if self.on_retry:
            self.on_retry(reason, seconds)
        time.sleep(seconds)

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
                     max_attempts: int | None = None) -> tuple[int, dict[str, Any]]:
        """PUT one keyframe: (status, body), 201 new or 200 already there with the same content. A 503 or 429
        (backpressure) is waited out as Retry-After says and sent again (``max_attempts`` times at most, default
        the policy's ``throttle_attempts``): a keyframe is never dropped. The PUT is idempotent, so connection
        errors and 5xx are retried too."""
        policy = self.retry if max_attempts is None else RetryPolicy(
            attempts=self.retry.attempts, throttle_attempts=max_attempts, backoff=self.retry.backoff,
            max_backoff=self.retry.max_backoff)
        r = self._send("PUT", f"/v1/maps/{map_id}/keyframes/{keyframe_id}", files=parts, idempotent=True,
                       policy=policy)
        out: dict[str, Any] = self._json(r)
        return r.status_code, out

    def get_keyframe_put(self, map_id: str, keyframe_id: str, parts: dict[str, tuple[str, bytes, str]]
                         ) -> tuple[bool, KeyframeOut]:
        """``put_keyframe`` typed: (created, the answer)."""
        code, body = self.put_keyframe(map_id, keyframe_id, parts)
        return code == 201, KeyframeOut.model_validate(body)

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
        """Batch the keyframes still waiting for a full batch (a repeat finds nothing left: safe to retry)."""
        out: dict[str, Any] = self._json(self._send("POST", f"/v1/maps/{map_id}/flush", idempotent=True))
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
        the download starts over. A dropped connection, a 429/503 or a 5xx is retried by the policy, continuing
        the ``.part``. Returns the size of the file."""
        failures = 0
        while True:
            try:
                return self._download_once(url, Path(path), params, progress)
            except httpx.TransportError as e:
                failures += 1
                if failures >= self.retry.attempts:
                    raise
                self._pause(type(e).__name__, self.retry.delay(failures - 1, self._rng))
            except ApiError as e:
                failures += 1
                if (e.status_code < 500 and e.status_code != 429) or failures >= self.retry.attempts:
                    raise
                wait = e.retry_after if e.retry_after is not None else self.retry.delay(failures - 1, self._rng)
                self._pause(str(e.status_code), wait)

    def _download_once(self, url: str, path: Path, params: dict[str, Any] | None,
                       progress: Callable[[int, int], None] | None) -> int:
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
            for chunk in r.iter_bytes():  # as it arrives: a dropped connection keeps what came
                f.write(chunk)
                done += len(chunk)
                if progress:
                    progress(done, total)
            f.flush()
            os.fsync(f.fileno())
        os.replace(part, path)
        etag_file.unlink(missing_ok=True)
        return done

    def download_submap(self, map_id: str, submap_id: str, path: Path,
                        progress: Callable[[int, int], None] | None = None) -> int:
        """Stream one submap's ``points.ply`` (world frame) to ``path`` (see ``download``)."""
        return self.download(f"/v1/maps/{map_id}/submaps/{submap_id}/points.ply", path, progress=progress)

    def delete_map(self, map_id: str) -> None:
        """Delete a map and all its data (204; a 404 when there is no such map)."""
        self._ok(self._send("DELETE", f"/v1/maps/{map_id}"))

    def get_map(self, map_id: str) -> MapStatus:
        """A map's status, typed."""
        return MapStatus.model_validate(self.map_status(map_id))

    def get_maps(self, page_size: int = 100) -> Iterator[MapStatus]:
        """Every map of the tenant, typed (all pages)."""
        for m in self.list_maps(page_size):
            yield MapStatus.model_validate(m)

    def get_submaps(self, map_id: str) -> list[SubmapOut]:
        """A map's submaps, typed."""
        return [SubmapOut.model_validate(s) for s in self.submaps(map_id)]

    def get_trajectory(self, map_id: str) -> Trajectory:
        """The current poses (one per keyframe, by timestamp) and the trajectory version, typed."""
        return Trajectory.model_validate(self._json(self._send("GET", f"/v1/maps/{map_id}/trajectory")))

    def get_flush(self, map_id: str) -> FlushAccepted:
        """``flush`` typed: the submaps it started."""
        return FlushAccepted.model_validate(self.flush(map_id))

    def subscribe(self, map_id: str, last_event_id: str | None = None, reconnect: bool = True,
                  read_timeout: float = 60.0) -> EventSubscription:
        """The map's live events (``Event``): a ``map`` snapshot first, then ``keyframe``, ``submap``, ``map``,
        ``trajectory`` and ``error`` events; a dropped stream is reopened with ``Last-Event-ID`` so that no event
        is seen twice. ``read_timeout`` (s) must exceed the server's keep-alive interval (15 s)."""
        return EventSubscription(self, map_id, last_event_id=last_event_id, reconnect=reconnect,
                                 read_timeout=read_timeout)

    def trajectory_tum(self, map_id: str) -> str:
        return self._ok(self._send("GET", f"/v1/maps/{map_id}/trajectory", headers={"Accept": "text/plain"})).text

    def submaps(self, map_id: str) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = self._json(self._send("GET", f"/v1/maps/{map_id}/submaps"))
        return out

    def put_trajectory(self, map_id: str, poses: dict[str, np.ndarray],
                       loops: Sequence[tuple[str, str]] = ()) -> int:
        """Corrected poses ``T_world_cam`` (4, 4) by keyframe id and loop-closure pairs; the new trajectory
        version. Not retried after it may have reached the server (each accepted update bumps the version)."""
        body: dict[str, list[dict[str, Any]]] = {"poses": [], "loop_closures": [{"a": a, "b": b} for a, b in loops]}
        for kf, T in poses.items():
            q, t = pose_to_quat_t(T)
            body["poses"].append({"keyframe_id": kf, "position": t.tolist(), "orientation_xyzw": q.tolist()})
        return int(self._json(self._send("PUT", f"/v1/maps/{map_id}/trajectory", json=body,
                                         idempotent=False))["trajectory_version"])

    def put_trajectory_json(self, map_id: str, body: dict[str, Any]) -> int:
        """Send a ``TrajectoryUpdate`` body (``{"poses": [...], "loop_closures": [{"a": .., "b": ..}]}``) as it is;
        the new trajectory version."""
        r = self._send("PUT", f"/v1/maps/{map_id}/trajectory", json=body, idempotent=False)
        return int(self._json(r)["trajectory_version"])

    def put_trajectory_file(self, map_id: str, path: Path) -> int:
        """Send a trajectory file as it is: ``.json`` as JSON (``{"poses": [...], "loop_closures": [...]}``),
        anything else as TUM text lines. Returns the trajectory version."""
        path = Path(path)
        ctype = "application/json" if path.suffix.lower() == ".json" else "text/plain"
        r = self._send("PUT", f"/v1/maps/{map_id}/trajectory", content=path.read_bytes(),
                       headers={"Content-Type": ctype}, idempotent=False)
        return int(self._json(r)["trajectory_version"])


def _retry_after(r: httpx.Response, default: float | None = 1.0) -> float | None:
    """Seconds from a Retry-After header (delta-seconds; an HTTP date or garbage falls back to ``default``)."""
    value = r.headers.get("Retry-After")
    if value is None:
        return default
    try:
        return max(0.0, float(value))
    except ValueError:
        return default
