"""A written battery of hostile inputs against a live server: every bad keyframe, metadata or trajectory of
issue 14 (defects 2, 3, 5, 6) and of the earlier hostile-input tests. Each must get a 4xx problem+json and
leave nothing stored: afterwards the keyframe is unknown, the map counts nothing, and a good keyframe under the
same id is accepted (201)."""

from __future__ import annotations

import json
import threading
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import LiveServer
from tests.reliability.support import PROBLEM
from tests.service.api_support import depth_png, jpeg, meta, npy, png, upload

W, H = 160, 120
MAP_CONFIG = {"processing_resolution": 252, "keyframe_selection": "all", "batch_size": 64}


def _png_chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    out, i = [], 8
    while i + 8 <= len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        out.append((data[i + 4:i + 8], data[i + 8:i + 8 + n]))
        i += 12 + n
    return out


def _png_from_chunks(chunks: list[tuple[bytes, bytes]]) -> bytes:
    body = b"".join(len(d).to_bytes(4, "big") + t + d + zlib.crc32(t + d).to_bytes(4, "big") for t, d in chunks)
    return b"\x89PNG\r\n\x1a\n" + body


def png_header_only() -> bytes:
    """The signature and the IHDR chunk of a valid PNG: 33 bytes, no image data, no IEND."""
    return png(W, H)[:33]


def png_bad_crc() -> bytes:
    """A complete PNG with one byte of its image data flipped (its IDAT CRC no longer matches)."""
    p = bytearray(png(W, H))
    p[p.find(b"IDAT") + 100] ^= 0xFF
    return bytes(p)


def png_bomb(side: int = 30000) -> bytes:
    """A decompression bomb: a valid, tiny PNG whose header says ``side`` x ``side`` pixels."""
    row = b"\0" + b"\0" * side
    idat = zlib.compress(row * 64, 9)  # only the first rows: the header alone must refuse it
    ihdr = side.to_bytes(4, "big") * 2 + bytes([8, 0, 0, 0, 0])
    return _png_from_chunks([(b"IHDR", ihdr), (b"IDAT", idat), (b"IEND", b"")])


def jpeg_bogus_huffman() -> bytes:
    """A complete JPEG whose first Huffman table has impossible code counts (the decoders give up)."""
    j = bytearray(jpeg(W, H))
    d = j.find(b"\xff\xc4")
    j[d + 5:d + 21] = b"\xff" * 16
    return bytes(j)


def truncated_npy(shape: tuple[int, int] = (H, W)) -> bytes:
    b = npy(np.ones(shape, np.float32))
    return b[: len(b) // 2]


def truncated_depth_png() -> bytes:
    d = depth_png(W, H)
    return d[: len(d) - 20]


def confidence_png(trunc: bool) -> bytes:
    from scarf_service.io.images import encode_png

    c = encode_png(np.random.default_rng(1).integers(0, 255, (H, W), dtype=np.uint8))
    return c[: len(c) // 2] if trunc else c


def deep_json(depth: int) -> str:
    return "[" * depth + "]" * depth


def big_int(digits: int) -> str:
    return "1" + "0" * (digits - 1)


def meta_json(**over: object) -> str:
    return json.dumps(meta(0, w=W, h=H, **over))


def meta_with_raw(field: str, raw: str) -> str:
    """The metadata JSON with one value replaced by raw JSON text (numbers and nesting json.dumps won't write)."""
    return meta_json(**{field: "@@RAW@@"}).replace('"@@RAW@@"', raw)


@dataclass
class Bad:
    meta: str
    image: bytes
    image_type: str = "image/jpeg"
    depth: tuple[str, bytes, str] | None = None
    confidence: tuple[str, bytes, str] | None = None


def _cam(**over: float) -> dict:
    return {**meta(0, w=W, h=H)["camera"], **over}


OCT = "application/octet-stream"
CASES: list[object] = [
    # defect 2: truncated and corrupt images
    pytest.param(lambda: Bad(meta_json(), jpeg(W, H)[:300]), id="jpeg-first-300-bytes"),
    pytest.param(lambda: Bad(meta_json(), jpeg(W, H)[: len(jpeg(W, H)) // 2]), id="jpeg-truncated-half"),
    pytest.param(lambda: Bad(meta_json(), jpeg(W, H)[:-2]), id="jpeg-without-end-marker"),
    pytest.param(lambda: Bad(meta_json(), jpeg_bogus_huffman()), id="jpeg-bogus-huffman-table"),
    pytest.param(lambda: Bad(meta_json(), png_header_only(), "image/png"), id="png-header-only"),
    pytest.param(lambda: Bad(meta_json(), png(W, H)[: len(png(W, H)) // 2], "image/png"), id="png-truncated-half"),
    pytest.param(lambda: Bad(meta_json(), png_bad_crc(), "image/png"), id="png-bad-idat-crc"),
    pytest.param(lambda: Bad(meta_json(), jpeg(W, H), depth=("d.png", truncated_depth_png(), "image/png")),
                 id="depth-png-truncated"),
    pytest.param(lambda: Bad(meta_json(), jpeg(W, H), depth=("d.npy", truncated_npy(), OCT)), id="depth-npy-truncated"),
    # defect 5: truncated confidence maps
    pytest.param(lambda: Bad(meta_json(), jpeg(W, H), confidence=("c.npy", truncated_npy(), OCT)),
                 id="confidence-npy-truncated"),
    pytest.param(lambda: Bad(meta_json(), jpeg(W, H), confidence=("c.png", confidence_png(True), "image/png")),
                 id="confidence-png-truncated"),
    # defect 3: absurd intrinsics
    pytest.param(lambda: Bad(meta_json(camera=_cam(fx=1e-300, fy=1e-300)), jpeg(W, H)), id="fx-fy-1e-300"),
    # defect 5: JSON that breaks the decoder
    pytest.param(lambda: Bad(meta_with_raw("timestamp", big_int(5000)), jpeg(W, H)), id="meta-5000-digit-integer"),
    pytest.param(lambda: Bad(meta_with_raw("extra", deep_json(10_000)), jpeg(W, H)), id="meta-10000-deep-nesting"),
    # defect 6: implausible timestamps
    pytest.param(lambda: Bad(meta_json(timestamp=1e308), jpeg(W, H)), id="timestamp-1e308"),
    pytest.param(lambda: Bad(meta_json(timestamp=1.7e18), jpeg(W, H)), id="timestamp-nanoseconds-as-seconds"),
    # the earlier hostile-input tests
    pytest.param(lambda: Bad(meta_with_raw("timestamp", "NaN"), jpeg(W, H)), id="timestamp-NaN"),
    pytest.param(lambda: Bad(meta_with_raw("timestamp", "-Infinity"), jpeg(W, H)), id="timestamp-minus-infinity"),
    pytest.param(lambda: Bad(meta_json(pose={"position": [0, 0, float("nan")], "orientation_xyzw": [0, 0, 0, 1]}),
                             jpeg(W, H)), id="pose-NaN"),
    pytest.param(lambda: Bad(meta_json(pose={"position": [0, 0, 1e309], "orientation_xyzw": [0, 0, 0, 1]}),
                             jpeg(W, H)), id="pose-overflow"),
    pytest.param(lambda: Bad(meta_json(pose={"position": [0, 0, 0], "orientation_xyzw": [0, 0, 0, 0]}),
                             jpeg(W, H)), id="quaternion-zero"),
    pytest.param(lambda: Bad(meta_json(camera=_cam(fx=float("inf"))), jpeg(W, H)), id="fx-infinite"),
    pytest.param(lambda: Bad(meta_json(camera=_cam(cx=float("nan"))), jpeg(W, H)), id="cx-NaN"),
    pytest.param(lambda: Bad(meta_json(depth_scale=-1), jpeg(W, H)), id="depth-scale-negative"),
    pytest.param(lambda: Bad("[]", jpeg(W, H)), id="meta-json-array"),
    pytest.param(lambda: Bad('"x"', jpeg(W, H)), id="meta-json-string"),
    pytest.param(lambda: Bad("{", jpeg(W, H)), id="meta-not-json"),
    pytest.param(lambda: Bad("\udcff", jpeg(W, H)), id="meta-not-utf8"),
    pytest.param(lambda: Bad(meta_json(), png_bomb(), "image/png"), id="png-decompression-bomb"),
    pytest.param(lambda: Bad(meta_json(), b""), id="image-empty"),
    pytest.param(lambda: Bad(meta_json(), b"\xff\xd8\xff"), id="image-jpeg-magic-only"),
    pytest.param(lambda: Bad(meta_json(), jpeg(64, 48)), id="image-size-differs-from-camera"),
]


@pytest.fixture
def fresh_map(idle_server: LiveServer) -> tuple[httpx.Client, str]:
    c = httpx.Client(base_url=idle_server.url, timeout=30)
    r = c.post("/v1/maps", json={"config": MAP_CONFIG})
    assert r.status_code == 201, r.text
    return c, r.json()["map_id"]


def assert_refused(r: httpx.Response) -> dict:
    """A 4xx that is about the input (not auth, not a missing map, not a conflict), as problem+json."""
    assert 400 <= r.status_code < 500 and r.status_code not in (401, 403, 404, 409), (r.status_code, r.text[:300])
    assert r.headers["content-type"].startswith(PROBLEM), r.headers["content-type"]
    body = r.json()
    assert body["status"] == r.status_code and body["title"] and body["detail"], body
    return body


def assert_nothing_stored(c: httpx.Client, data_dir: Path, map_id: str, kf: str) -> None:
    assert c.get(f"/v1/maps/{map_id}/keyframes/{kf}").status_code == 404
    st = c.get(f"/v1/maps/{map_id}").json()
    assert st["keyframes"] == {"received": 0, "selected": 0} and st["submaps"]["total"] == 0, st
    kf_dir = data_dir / "tenants" / "default" / "maps" / map_id / "keyframes"
    assert not kf_dir.exists() or not [p.name for p in kf_dir.iterdir() if not p.name.startswith(".")]
    assert c.get(f"/v1/maps/{map_id}/trajectory").json()["poses"] == []


def _send(c: httpx.Client, map_id: str, kf: str, bad: Bad) -> httpx.Response:
    extra = {k: v for k, v in (("depth", bad.depth), ("confidence", bad.confidence)) if v is not None}
    body = bad.meta.encode("utf-8", "surrogateescape")
    return upload(c, map_id, kf, body, bad.image, image_type=bad.image_type, **extra)


@pytest.mark.parametrize("make", CASES)
def test_bad_keyframe_is_refused_and_nothing_stored(make: Callable[[], Bad], fresh_map: tuple[httpx.Client, str],
                                                   idle_server: LiveServer) -> None:
    c, m = fresh_map
    assert_refused(_send(c, m, "kf-bad", make()))
    assert_nothing_stored(c, idle_server.data_dir, m, "kf-bad")
    # nothing was poisoned: the good keyframe under the same id, in the same session, is accepted
    good = upload(c, m, "kf-bad", meta(1, w=W, h=H), jpeg(W, H), depth=("d.png", depth_png(W, H), "image/png"),
                  confidence=("c.png", confidence_png(False), "image/png"))
    assert good.status_code == 201, good.text
    assert c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] == 1


def _traj(position: str, kf: str = "kf-0", loops: str = "[]") -> str:
    pose = f'{{"keyframe_id": "{kf}", "position": [{position}, 0, 0], "orientation_xyzw": [0, 0, 0, 1]}}'
    return f'{{"poses": [{pose}], "loop_closures": {loops}}}'


@pytest.mark.parametrize("body", [
    pytest.param(_traj(big_int(5000)), id="5000-digit-integer"),
    pytest.param(_traj("0", loops=deep_json(10_000)), id="10000-deep-nesting"),
    pytest.param(_traj("NaN"), id="NaN"),
    pytest.param(_traj("1e400"), id="overflow"),
    pytest.param(_traj("0", kf="nosuch"), id="unknown-keyframe"),
    pytest.param('{"poses": "', id="not-json"),
    pytest.param("\udcab\udcff", id="not-utf8"),
])
def test_bad_trajectory_is_refused_and_nothing_changes(body: str, fresh_map: tuple[httpx.Client, str]) -> None:
    c, m = fresh_map
    assert upload(c, m, "kf-0", meta(0, w=W, h=H), jpeg(W, H)).status_code == 201
    before = c.get(f"/v1/maps/{m}/trajectory").json()
    version = c.get(f"/v1/maps/{m}").json()["trajectory_version"]
    r = c.put(f"/v1/maps/{m}/trajectory", content=body.encode("utf-8", "surrogateescape"),
              headers={"content-type": "application/json"})
    assert_refused(r)
    assert c.get(f"/v1/maps/{m}/trajectory").json() == before
    assert c.get(f"/v1/maps/{m}").json()["trajectory_version"] == version


@pytest.mark.parametrize("first", [
    pytest.param(1e308, id="1e308"),
    pytest.param(1.7e18, id="nanoseconds"),
])
def test_absurd_first_timestamp_does_not_block_the_session(first: float, fresh_map: tuple[httpx.Client, str]) -> None:
    c, m = fresh_map
    r = upload(c, m, "kf-0", meta(0, w=W, h=H, timestamp=first), jpeg(W, H))
    later = [upload(c, m, f"kf-{i}", meta(i, w=W, h=H, timestamp=100.0 + i), jpeg(W, H, seed=i)) for i in (1, 2)]
    assert r.status_code == 422 or 400 <= r.status_code < 500, r.text
    assert [x.status_code for x in later] == [201, 201], [x.text for x in later]


@pytest.mark.parametrize("kf", ["..", "%2e%2e", ".", "a%2Fb", "..%2F..%2Fetc", "%00", "a%5Cb", "kf%0D", "%20kf"])
def test_path_like_keyframe_ids_are_refused(kf: str, fresh_map: tuple[httpx.Client, str],
                                            idle_server: LiveServer) -> None:
    c, m = fresh_map
    r = upload(c, m, kf, meta(0, w=W, h=H), jpeg(W, H))
    assert 400 <= r.status_code < 500, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM)
    st = c.get(f"/v1/maps/{m}").json()
    assert st["keyframes"]["received"] == 0
    root = idle_server.data_dir / "tenants" / "default" / "maps" / m
    assert not [p for p in root.rglob("*") if p.is_file() and p.parent.name not in ("", m)
                and "keyframes" in p.parts], sorted(root.rglob("*"))


def test_concurrent_same_id_uploads_store_one(fresh_map: tuple[httpx.Client, str], idle_server: LiveServer) -> None:
    """8 clients race to upload the same keyframe id with different images: one 201, the others 409, and
    the stored keyframe is one of them, whole."""
    c, m = fresh_map
    images = [jpeg(W, H, seed=s) for s in range(8)]
    codes: list[int] = [0] * len(images)
    barrier = threading.Barrier(len(images))

    def go(i: int) -> None:
        with httpx.Client(base_url=idle_server.url, timeout=30) as cl:
            barrier.wait()
            codes[i] = upload(cl, m, "kf-race", meta(0, w=W, h=H), images[i]).status_code

    ths = [threading.Thread(target=go, args=(i,)) for i in range(len(images))]
    for t in ths:
        t.start()
    for t in ths:
        t.join(60)
    assert sorted(codes) == [201] + [409] * (len(images) - 1), codes
    winner = images[codes.index(201)]
    kf_dir = idle_server.data_dir / "tenants" / "default" / "maps" / m / "keyframes" / "kf-race"
    stored = [p for p in kf_dir.iterdir() if p.name.startswith("image")]
    assert len(stored) == 1 and stored[0].read_bytes() == winner
    assert upload(c, m, "kf-race", meta(0, w=W, h=H), winner).status_code == 200
    assert c.get(f"/v1/maps/{m}").json()["keyframes"]["received"] == 1


def test_id_with_a_trailing_newline_is_refused(fresh_map: tuple[httpx.Client, str]) -> None:
    c, m = fresh_map
    try:
        r = upload(c, m, "kf%0A", meta(0, w=W, h=H), jpeg(W, H))
        answered = r.status_code
    except httpx.RemoteProtocolError:  # the server dropped the connection without an answer
        answered = 0
    received = c.get(f"/v1/maps/{m}").json()["keyframes"]["received"]
    assert (answered, received) == (422, 0)
