"""Matcher construction by name, cached per process (models load once)."""

from __future__ import annotations

import threading
from pathlib import Path

from scarf_service.engine.matching.base import Matcher
from scarf_service.errors import BackendUnavailableError, ConfigError

MATCHERS: tuple[str, ...] = ("sift", "lightglue")
#: the environment variable the service settings read the LightGlue weights directory from
LIGHTGLUE_WEIGHTS_ENV = "SCARF_LIGHTGLUE_WEIGHTS"

_cache: dict[tuple[str, str, str], Matcher] = {}
_lock = threading.Lock()


def create_matcher(name: str, *, lightglue_weights: str | Path | None = None, device: str = "cpu") -> Matcher:
    """The matcher called ``name`` (``"sift"`` | ``"lightglue"``), built once per (name, weights, device).

    Raises ``ConfigError`` for an unknown name and ``BackendUnavailableError`` for LightGlue without a
    weights directory (configured through ``SCARF_LIGHTGLUE_WEIGHTS``) or with unusable weights.
    This function reads no environment: the settings layer passes ``lightglue_weights``.
    """
    if name not in MATCHERS:
        raise ConfigError(f"unknown matcher {name!r}; expected one of {list(MATCHERS)}")
    if name == "sift":
        key = ("sift", "", "")
    else:
        if lightglue_weights is None or str(lightglue_weights) == "":
            raise BackendUnavailableError(
                f"matcher 'lightglue' needs local weights: set {LIGHTGLUE_WEIGHTS_ENV} to a directory "
                "holding disk.pth and lightglue_disk.pth (or use matcher 'sift')"
            )
        key = ("lightglue", str(Path(lightglue_weights).expanduser().resolve()), str(device))
    with _lock:  # construction under the lock: two threads never load the same model twice
        m = _cache.get(key)
        if m is None:
            if name == "sift":
                from scarf_service.engine.matching.sift import SiftMatcher

                m = SiftMatcher()
            else:
                from scarf_service.engine.matching.lightglue import LightGlueMatcher

                m = LightGlueMatcher(key[1], device=device)
            _cache[key] = m
        return m


def clear_matcher_cache() -> None:
    """Forget every cached matcher (tests, or after weights changed on disk)."""
    with _lock:
        _cache.clear()
