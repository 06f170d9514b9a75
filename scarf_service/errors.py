"""The ScarfError family: domain errors raised by every layer, mapped to HTTP problems at the edge."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any


class ScarfError(Exception):
    """Base class of every error scarf raises on purpose."""


class InvalidInputError(ScarfError, ValueError):
    """Input that breaks a documented precondition (shape, finiteness, range)."""


class GeometryError(InvalidInputError):
    """Bad geometry: non-finite poses, non-orthonormal rotations, bad intrinsics, degenerate alignment."""


class CameraModelError(InvalidInputError):
    """Unknown camera model or distortion coefficients that do not fit the model."""


class ConfigError(ScarfError, ValueError):
    """A setting or map configuration value that cannot be used."""


class BackendUnavailableError(ScarfError, RuntimeError):
    """A depth or matching backend cannot run here (missing weights, missing package)."""


class NotFoundError(ScarfError, LookupError):
    """A map, keyframe or submap that does not exist (or belongs to another tenant)."""


class ConflictError(ScarfError):
    """The same id with different content."""


class StorageError(ScarfError, OSError):
    """Storage failed (out of space, unreadable)."""


Loc = Sequence[int | str]  # where a pydantic error is: field names and list indices


def dotted(loc: Loc, prefix: str = "") -> str:
    """``("poses", 0, "position")`` -> ``"poses.0.position"`` (after ``prefix.`` when given)."""
    path = ".".join(str(x) for x in loc)
    return f"{prefix}.{path}" if prefix and path else prefix or path


def validation_message(errors: Iterable[Mapping[str, Any]], where: Callable[[Loc], str] = dotted,
                       limit: int | None = None) -> str:
    """pydantic validation errors as one line, ``"{where(loc)}: {msg}; ..."`` (the first ``limit`` of them)."""
    parts = []
    for err in list(errors)[:limit]:
        loc = where(tuple(err.get("loc", ())))
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    return "; ".join(parts)
