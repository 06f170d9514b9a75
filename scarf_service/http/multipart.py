"""Streaming multipart/form-data parsing with per-part size limits checked while the body arrives.

The body is scanned for the boundary with ``bytes.find`` (C), chunk by chunk: a part's bytes are copied once,
into the part, and no Python code runs per byte or per line of data. This is the upload path of every
keyframe, and a general-purpose callback parser cost several times as much CPU here."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

from python_multipart.multipart import parse_options_header

from scarf_service.errors import InvalidInputError


class PartTooLargeError(InvalidInputError):
    """A part exceeds the per-part byte limit (HTTP 413)."""


class UnsupportedMediaError(InvalidInputError):
    """The request body (or a part) has a content type we do not accept (HTTP 415)."""


PartTooLarge = PartTooLargeError  # older names
UnsupportedMedia = UnsupportedMediaError

MAX_HEADER_BYTES = 16384  # the header block of one part


@dataclass
class Part:
    name: str
    filename: str | None
    content_type: str | None
    data: bytearray = field(default_factory=bytearray)
    checked: bool = False  # the inspect hook is done with this part
    complete: bool = False  # all of the part's bytes have arrived


PartHook = Callable[[Part], bool]
"""Called with a part as its bytes arrive (first with no data, once its headers are read); raises to refuse
the request, returns True when it has seen enough of the part; ``part.complete`` on the last call."""


class _Parser:
    """The state machine: preamble -> (headers -> data)* -> epilogue, fed with chunks of the body."""

    def __init__(self, boundary: bytes, allowed: set[str], max_part_bytes: int, inspect: PartHook | None) -> None:
        self.delim = b"\r\n--" + boundary  # every delimiter but the first starts with CRLF
        self.allowed = allowed
        self.max_part_bytes = max_part_bytes
        self.inspect = inspect
        self.buf = bytearray(b"\r\n")  # so that a first delimiter at offset 0 matches too
        self.state = "preamble"
        self.scan = 0  # where the search for the end of a header block resumes
        self.part: Part | None = None
        self.parts: dict[str, Part] = {}

    def feed(self, chunk: bytes) -> None:
        self.buf += chunk
        while self._step():
            pass

    def _step(self) -> bool:
        """Advance as far as the buffered bytes allow; True when something was consumed."""
        buf = self.buf
        if self.state == "preamble":
            i = buf.find(self.delim)
            if i < 0:
                del buf[:max(0, len(buf) - len(self.delim) + 1)]
                return False
            del buf[:i + len(self.delim)]
            self.state = "after_delim"
            return True
        if self.state == "after_delim":
            if len(buf) < 2:
                return False
            if buf[:2] == b"--":
                self.state = "epilogue"
                buf.clear()
                return False
            eol = buf.find(b"\r\n")  # transport padding (spaces, tabs) may precede the line break
            if eol < 0:
                if len(buf) > 256:
                    raise InvalidInputError("malformed multipart body: no line break after a boundary")
                return False
            if buf[:eol].strip(b" \t"):
                raise InvalidInputError("malformed multipart body: text after a boundary")
            del buf[:eol + 2]
            self.state = "headers"
            return True
        if self.state == "headers":
            if len(buf) < 2:
                return False
            if buf[:2] == b"\r\n":
                self._begin_part(b"")  # a part without header lines (refused: it has no name)
            end = buf.find(b"\r\n\r\n", self.scan)
            if end < 0:
                if len(buf) > MAX_HEADER_BYTES:
                    raise InvalidInputError(f"multipart part headers exceed {MAX_HEADER_BYTES} bytes")
                self.scan = max(0, len(buf) - 3)  # the next chunk is searched from here, not from the start
                return False
            self.scan = 0
            self._begin_part(bytes(buf[:end]))
            del buf[:end + 4]
            self.state = "data"
            return True
        if self.state == "data":
            i = buf.find(self.delim)
            if i < 0:
                keep = len(self.delim) - 1  # the start of a delimiter may be at the end of this chunk
                if len(buf) > keep:
                    self._data(memoryview(buf)[:len(buf) - keep])
                    del buf[:len(buf) - keep]
                return False
            self._data(memoryview(buf)[:i])
            self._end_part()
            del buf[:i + len(self.delim)]
            self.state = "after_delim"
            return True
        buf.clear()  # epilogue: ignored
        return False

    def _begin_part(self, raw: bytes) -> None:
        headers: dict[str, bytes] = {}
        for line in raw.split(b"\r\n"):
            if not line:
                continue
            name, sep, value = line.partition(b":")
            if not sep:
                raise InvalidInputError("malformed multipart part header")
            headers[name.strip().decode("latin-1").lower()] = value.strip()
        disp, opts = parse_options_header(headers.get("content-disposition", b""))
        part_name = opts.get(b"name", b"").decode("utf-8", "replace")
        if disp != b"form-data" or not part_name:
            raise InvalidInputError("a multipart part has no form-data name")
        if part_name not in self.allowed:
            raise InvalidInputError(f"unexpected part {part_name!r}; allowed: {sorted(self.allowed)}")
        if part_name in self.parts:
            raise InvalidInputError(f"part {part_name!r} given twice")
        fn = opts.get(b"filename")
        ct = headers.get("content-type")
        part = Part(name=part_name, filename=fn.decode("utf-8", "replace") if fn else None,
                    content_type=ct.decode("latin-1") if ct else None)
        self.parts[part_name] = part
        self.part = part
        self._inspect(part)

    def _data(self, data: memoryview) -> None:
        part = self.part
        if part is None or not len(data):
            return
        if len(part.data) + len(data) > self.max_part_bytes:
            raise PartTooLargeError(f"part {part.name!r} exceeds {self.max_part_bytes} bytes")
        part.data += data
        self._inspect(part)

    def _end_part(self) -> None:
        part = self.part
        if part is not None:
            part.complete = True
            self._inspect(part)
        self.part = None

    def _inspect(self, part: Part) -> None:
        if self.inspect is not None and not part.checked:
            part.checked = self.inspect(part)


async def parse_multipart(content_type: str, body: AsyncIterator[bytes], allowed: set[str],
                          max_part_bytes: int, max_total_bytes: int,
                          inspect: PartHook | None = None) -> dict[str, Part]:
    """Parse a multipart body into named parts, refusing unknown part names, duplicate names, parts over
    ``max_part_bytes`` and bodies over ``max_total_bytes`` as soon as the limit is crossed. ``inspect`` sees
    each part while it streams in (content type, file header) so that bad parts are refused early."""
    ctype, params = parse_options_header(content_type or "")
    if ctype != b"multipart/form-data":
        raise UnsupportedMediaError(f"expected multipart/form-data, got {content_type or 'no content type'}")
    boundary = params.get(b"boundary")
    if not boundary:
        raise InvalidInputError("multipart/form-data without a boundary")
    if len(boundary) > 70:
        raise InvalidInputError("multipart boundary longer than 70 characters (RFC 2046)")
    parser = _Parser(boundary, allowed, max_part_bytes, inspect)
    total = 0
    async for chunk in body:
        total += len(chunk)
        if total > max_total_bytes:
            raise PartTooLargeError(f"request body exceeds {max_total_bytes} bytes")
        if chunk:
            parser.feed(chunk)
    if parser.state != "epilogue":
        raise InvalidInputError("malformed multipart body: it ends before the closing boundary")
    return parser.parts
