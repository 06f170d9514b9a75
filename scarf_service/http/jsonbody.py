"""Bounded JSON decoding for request bodies and multipart parts: size, nesting depth and number length are
limited, and every decoder failure is a 422 (never a 500)."""

from __future__ import annotations

import json
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError
from starlette.requests import Request

from scarf_service.errors import InvalidInputError, validation_message
from scarf_service.http.multipart import PartTooLargeError

M = TypeVar("M", bound=BaseModel)

MAX_DEPTH = 32  # nesting levels of arrays and objects (our documents use at most 4)


def nesting_depth(value: Any) -> int:
    """The nesting depth of decoded JSON (a scalar: 0), walked without recursion."""
    depth = 0
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            v = list(v.values())
        if isinstance(v, list):
            depth = max(depth, d + 1)
            stack.extend((x, d + 1) for x in v if isinstance(x, dict | list))
    return depth


def load_json(data: bytes, what: str, max_bytes: int, max_depth: int = MAX_DEPTH) -> Any:
    """Decode ``data`` (UTF-8 JSON) or raise: PartTooLargeError (413) over ``max_bytes``, InvalidInputError (422)
    for malformed text, numbers over Python's digit limit, or nesting deeper than ``max_depth``."""
    if len(data) > max_bytes:
        raise PartTooLargeError(f"{what} exceeds {max_bytes} bytes")
    try:
        value = json.loads(data)
    except json.JSONDecodeError as e:
        raise InvalidInputError(f"{what} is not valid JSON: {e}") from None
    except RecursionError:
        raise InvalidInputError(f"{what} is nested too deeply (at most {max_depth} levels)") from None
    except (ValueError, UnicodeDecodeError) as e:  # e.g. an integer of thousands of digits
        raise InvalidInputError(f"{what} cannot be decoded: {str(e)[:200]}") from None
    if nesting_depth(value) > max_depth:
        raise InvalidInputError(f"{what} is nested too deeply (at most {max_depth} levels)")
    return value


async def read_body(request: Request, max_bytes: int, what: str) -> bytes:
    """The request body, counted while it streams: PartTooLargeError (413) as soon as it exceeds ``max_bytes``
    (never read into memory whole)."""
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > max_bytes:
            raise PartTooLargeError(f"{what} exceeds {max_bytes} bytes")
    return bytes(body)


def load_model(data: bytes, model: type[M], what: str, max_bytes: int) -> M:
    """``data`` as ``model``: ``load_json``'s checks, then the model's (InvalidInputError, 422, naming the fields)."""
    raw = load_json(data, what, max_bytes)
    try:
        return model.model_validate(raw)
    except ValidationError as e:
        raise InvalidInputError(validation_message(e.errors(), limit=20)) from None
