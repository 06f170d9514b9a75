"""The streaming multipart parser: every way a body can be cut into chunks gives the same parts, and bad
bodies are refused with the error the HTTP layer maps to 413 / 415 / 422."""

from __future__ import annotations

import asyncio
import os
import random
from collections.abc import AsyncIterator

import pytest

from scarf_service.errors import InvalidInputError
from scarf_service.http.multipart import Part, PartTooLargeError, UnsupportedMediaError, parse_multipart

B = "b0undary-XyZ"
CT = f"multipart/form-data; boundary={B}"
ALLOWED = {"meta", "image", "depth"}


def body(parts: list[tuple[str, str | None, bytes]], preamble: bytes = b"", padding: bytes = b"",
         epilogue: bytes = b"") -> bytes:
    out = [preamble]
    for name, ctype, data in parts:
        out.append(f"--{B}".encode() + padding + b"\r\n")
        out.append(f'Content-Disposition: form-data; name="{name}"; filename="{name}.bin"\r\n'.encode())
        if ctype:
            out.append(f"Content-Type: {ctype}\r\n".encode())
        out.append(b"\r\n" + data + b"\r\n")
    out.append(f"--{B}--".encode() + epilogue)
    return b"".join(out)


async def _chunks(data: bytes, cuts: list[int]) -> AsyncIterator[bytes]:
    prev = 0
    for c in [*cuts, len(data)]:
        yield data[prev:c]
        prev = c


def parse(data: bytes, cuts: list[int] | None = None, max_part: int = 1 << 20, max_total: int = 1 << 22,
          inspect=None, ctype: str = CT) -> dict[str, Part]:  # type: ignore[no-untyped-def]
    return asyncio.run(parse_multipart(ctype, _chunks(data, cuts or []), ALLOWED, max_part, max_total, inspect))


def tricky_payload(n: int, seed: int) -> bytes:
    """Random bytes salted with CRLFs, dashes and partial delimiters (prefixes of the real one)."""
    rng = random.Random(seed)
    pieces = [rng.randbytes(rng.randint(0, 50)) for _ in range(n)]
    delim = f"\r\n--{B}".encode()
    salt = [b"\r\n", b"--", b"\r\n--", delim[:-1], delim[:5], b"\r\n\r\n", f"--{B}"[:-2].encode()]
    out = b"".join(p + rng.choice(salt) for p in pieces)
    while delim in out:  # a prefix followed by the right byte by chance: not a payload any more
        out = out.replace(delim, delim[:-1])
    return out


def test_every_chunking_gives_the_same_parts() -> None:
    meta = b'{"timestamp": 1.0}'
    image = tricky_payload(200, 1)
    depth = b""  # an empty part is a part
    data = body([("meta", "application/json", meta), ("image", "image/jpeg", image), ("depth", None, depth)],
                preamble=b"this is a preamble\r\n", padding=b" \t", epilogue=b"\r\nepilogue text")
    rng = random.Random(7)
    cut_sets = [[], list(range(1, len(data))),  # one byte at a time
                *[sorted(rng.sample(range(1, len(data)), k)) for k in (1, 2, 5, 30, 300) for _ in range(10)]]
    for cuts in cut_sets:
        parts = parse(data, cuts)
        assert set(parts) == {"meta", "image", "depth"}
        assert bytes(parts["meta"].data) == meta and parts["meta"].content_type == "application/json"
        assert bytes(parts["image"].data) == image and parts["image"].filename == "image.bin"
        assert bytes(parts["depth"].data) == b"" and parts["depth"].content_type is None
        assert all(p.complete for p in parts.values())


def test_inspect_sees_headers_first_then_data_then_completion() -> None:
    seen: list[tuple[str, int, bool]] = []

    def hook(p: Part) -> bool:
        seen.append((p.name, len(p.data), p.complete))
        return False

    image = os.urandom(5000)
    parse(body([("image", "image/png", image)]), cuts=[100, 2000, 4000], inspect=hook)
    assert seen[0] == ("image", 0, False)
    assert seen[-1] == ("image", 5000, True)
    lengths = [n for _, n, _ in seen]
    assert lengths == sorted(lengths)


def test_hook_that_is_done_is_not_called_again() -> None:
    calls: list[int] = []

    def hook(p: Part) -> bool:
        calls.append(len(p.data))
        return len(p.data) > 0

    parse(body([("image", None, os.urandom(3000))]), cuts=list(range(200, 3000, 200)), inspect=hook)
    assert len(calls) == 2  # the headers, then the first data


def test_refusals() -> None:
    ok = body([("meta", None, b"{}")])
    with pytest.raises(UnsupportedMediaError):
        parse(ok, ctype="application/json")
    with pytest.raises(InvalidInputError, match="without a boundary"):
        parse(ok, ctype="multipart/form-data")
    with pytest.raises(InvalidInputError, match="unexpected part 'other'"):
        parse(body([("other", None, b"x")]))
    with pytest.raises(InvalidInputError, match="given twice"):
        parse(body([("meta", None, b"{}"), ("meta", None, b"{}")]))
    with pytest.raises(PartTooLargeError, match="part 'image' exceeds 100 bytes"):
        parse(body([("image", None, os.urandom(101))]), max_part=100)
    parse(body([("image", None, os.urandom(100))]), max_part=100)  # exactly the limit is fine
    with pytest.raises(PartTooLargeError, match="request body exceeds"):
        parse(body([("image", None, os.urandom(500))]), max_total=400)
    with pytest.raises(InvalidInputError, match="ends before the closing boundary"):
        parse(ok[:-10])
    with pytest.raises(InvalidInputError, match="no form-data name"):
        parse(f"--{B}\r\nContent-Type: text/plain\r\n\r\nx\r\n--{B}--".encode())
    with pytest.raises(InvalidInputError, match="no form-data name"):
        parse(f"--{B}\r\n\r\nx\r\n--{B}--".encode())
    with pytest.raises(InvalidInputError, match="headers exceed"):
        parse(f"--{B}\r\nX-Long: {'a' * 20000}".encode())
    with pytest.raises(InvalidInputError, match="text after a boundary"):
        parse(f"--{B}junk\r\n".encode())


def test_refusal_comes_before_the_rest_of_the_body_is_read() -> None:
    """A part over the limit stops the parse at the chunk that crosses it: the rest is never pulled."""
    pulled: list[int] = []

    async def stream() -> AsyncIterator[bytes]:
        head = f'--{B}\r\nContent-Disposition: form-data; name="image"\r\n\r\n'.encode()
        yield head
        for i in range(100):
            pulled.append(i)
            yield b"x" * 1000

    with pytest.raises(PartTooLargeError):
        asyncio.run(parse_multipart(CT, stream(), ALLOWED, 5000, 1 << 30))
    assert len(pulled) == 6
