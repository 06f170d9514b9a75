"""Streaming multipart/form-data parsing with per-part size limits checked while the body arrives."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

from python_multipart.multipart import MultipartParser, parse_options_header

from scarf_service.errors import InvalidInputError


class PartTooLargeError(InvalidInputError):
    """A part exceeds the per-part byte limit (HTTP 413)."""


class UnsupportedMediaError(InvalidInputError):
    """The request body (or a part) has a content type we do not accept (HTTP 415)."""


PartTooLarge = PartTooLargeError  # older names
UnsupportedMedia = UnsupportedMediaError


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
    parts: dict[str, Part] = {}
    cur: dict = {"headers": {}, "field": b"", "value": b"", "part": None}
    errors: list[Exception] = []

    def on_part_begin() -> None:
        cur["headers"] = {}
        cur["part"] = None

    def on_header_field(data: bytes, start: int, end: int) -> None:
        cur["field"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        cur["value"] += data[start:end]

    def on_header_end() -> None:
        cur["headers"][cur["field"].decode("latin-1").lower()] = cur["value"]
        cur["field"] = b""
        cur["value"] = b""

    def on_headers_finished() -> None:
        disp, opts = parse_options_header(cur["headers"].get("content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        if disp != b"form-data" or not name:
            errors.append(InvalidInputError("a multipart part has no form-data name"))
            return
        if name not in allowed:
            errors.append(InvalidInputError(f"unexpected part {name!r}; allowed: {sorted(allowed)}"))
            return
        if name in parts:
            errors.append(InvalidInputError(f"part {name!r} given twice"))
            return
        fn = opts.get(b"filename")
        ct = cur["headers"].get("content-type")
        part = Part(name=name, filename=fn.decode("utf-8", "replace") if fn else None,
                    content_type=ct.decode("latin-1") if ct else None)
        parts[name] = part
        cur["part"] = part
        _inspect(part)

    def _inspect(part: Part) -> None:
        if inspect is None or part.checked:
            return
        try:
            part.checked = inspect(part)
        except Exception as e:  # reported after the parser returns
            errors.append(e)
            cur["part"] = None

    def on_part_data(data: bytes, start: int, end: int) -> None:
        part = cur["part"]
        if part is None:
            return
        if len(part.data) + (end - start) > max_part_bytes:
            errors.append(PartTooLargeError(f"part {part.name!r} exceeds {max_part_bytes} bytes"))
            cur["part"] = None
            return
        part.data += data[start:end]
        _inspect(part)

    def on_part_end() -> None:
        part = cur["part"]
        if part is not None:
            part.complete = True
            _inspect(part)

    parser = MultipartParser(boundary, {
        "on_part_begin": on_part_begin, "on_header_field": on_header_field, "on_header_value": on_header_value,
        "on_header_end": on_header_end, "on_headers_finished": on_headers_finished, "on_part_data": on_part_data,
        "on_part_end": on_part_end,
    })
    total = 0
    async for chunk in body:
        total += len(chunk)
        if total > max_total_bytes:
            raise PartTooLargeError(f"request body exceeds {max_total_bytes} bytes")
        parser.write(chunk)
        if errors:
            raise errors[0]
    parser.finalize()
    if errors:
        raise errors[0]
    return parts
