"""Bounded JSON decoding for request bodies and multipart parts: size, nesting depth and number length are
limited, and every decoder failure is a 422 (never a 500)."""

from __future__ import annotations

import json
from typing import Any

from scarf_service.errors import InvalidInputError
from scarf_service.http.multipart import PartTooLargeError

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
