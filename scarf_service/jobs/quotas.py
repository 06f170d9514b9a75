"""Per-tenant limits (maps, keyframes, stored bytes), checked on create and upload.

Usage is counted from storage (maps listed, ``keyframes_received`` summed over the maps' states, bytes summed
over the tenant's files) at most every ``REFRESH_S`` seconds per tenant, plus what this process accepted since:
limits are exact for one API process and may be overshot by what other processes accepted in one refresh
interval (soft limits, as the README says)."""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

from scarf_service.errors import ScarfError, StorageError
from scarf_service.storage.repository import MapRepository

REFRESH_S = 30.0  # seconds a tenant's counted usage is reused


class QuotaExceededError(ScarfError):
    """A per-tenant count limit (maps, keyframes) is reached (HTTP 429)."""


@dataclass
class Usage:
    """A tenant's usage: maps, keyframes received, bytes stored; ``at``: when counted (monotonic s)."""

    maps: int
    keyframes: int
    bytes: int
    at: float


@dataclass(frozen=True)
class Limits:
    """Per-tenant limits; 0 = none."""

    maps: int = 0
    keyframes: int = 0
    bytes: int = 0

    @property
    def any(self) -> bool:
        return bool(self.maps or self.keyframes or self.bytes)


def tree_bytes(path: str) -> int:
    """Bytes of the regular files under ``path`` (0 when missing)."""
    total = 0
    for dirpath, _, filenames in os.walk(path):
        for name in filenames:
            try:
                total += os.lstat(os.path.join(dirpath, name)).st_size
            except OSError:
                continue
    return total


class TenantQuotas:
    """Checks ``Limits`` for tenants of one repository (thread-safe)."""

    def __init__(self, repo: MapRepository, limits: Limits) -> None:
        self.repo = repo
        self.limits = limits
        self._usage: dict[str, Usage] = {}
        self._lock = threading.Lock()

    def _count(self, tenant: str) -> Usage:
        ids = self.repo.storage.list(f"tenants/{tenant}/maps")
        keyframes = 0
        if self.limits.keyframes:
            for mid in ids:
                try:
                    keyframes += self.repo.get_state(tenant, mid).keyframes_received
                except Exception:  # a map being deleted or created
                    continue
        root = self.repo.storage.local_path(f"tenants/{tenant}")
        size = tree_bytes(str(root)) if self.limits.bytes and root is not None else 0
        return Usage(len(ids), keyframes, size, time.monotonic())

    def usage(self, tenant: str) -> Usage:
        """The tenant's usage, recounted when older than ``REFRESH_S``."""
        with self._lock:
            u = self._usage.get(tenant)
            if u is None or time.monotonic() - u.at > REFRESH_S:
                u = self._usage[tenant] = self._count(tenant)
            return u

    def check_map(self, tenant: str) -> None:
        """Before creating a map: QuotaExceededError at the map limit."""
        if not self.limits.maps:
            return
        with self._lock:
            self._usage.pop(tenant, None)  # creating maps is rare: count exactly
        if self.usage(tenant).maps >= self.limits.maps:
            raise QuotaExceededError(f"tenant {tenant!r} has {self.limits.maps} maps, its limit "
                                     "(SCARF_TENANT_MAX_MAPS); delete one first")

    def check_upload(self, tenant: str, nbytes: int) -> None:
        """Before storing a keyframe of ``nbytes``: QuotaExceededError at the keyframe limit, StorageError
        (507) at the byte limit."""
        if not (self.limits.keyframes or self.limits.bytes):
            return
        u = self.usage(tenant)
        if self.limits.keyframes and u.keyframes >= self.limits.keyframes:
            raise QuotaExceededError(f"tenant {tenant!r} has {u.keyframes} keyframes, its limit "
                                     "(SCARF_TENANT_MAX_KEYFRAMES)")
        if self.limits.bytes and u.bytes + nbytes > self.limits.bytes:
            raise StorageError(f"tenant {tenant!r} would exceed its storage limit of {self.limits.bytes} bytes "
                               "(SCARF_TENANT_MAX_BYTES); delete a map first")

    def accepted(self, tenant: str, keyframes: int = 0, nbytes: int = 0, maps: int = 0) -> None:
        """Count what this process just stored (until the next recount)."""
        with self._lock:
            u = self._usage.get(tenant)
            if u is not None:
                u.keyframes += keyframes
                u.bytes += nbytes
                u.maps += maps
