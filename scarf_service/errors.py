"""The ScarfError family: domain errors raised by every layer, mapped to HTTP problems at the edge."""

from __future__ import annotations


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
