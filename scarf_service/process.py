"""Process-wide tuning done once at start-up by every `scarf` command (before the work starts)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_MMAP_THRESHOLD = -3  # glibc mallopt parameters (malloc.h)
M_ARENA_MAX = -8
MMAP_THRESHOLD_BYTES = 128 * 1024  # allocations at least this big get their own mapping, returned on free
ARENA_MAX = 2  # malloc arenas (glibc's default is 8 per core)


def tune_allocator() -> bool:
    """Keep a long-running server's memory from creeping up under load (glibc only; a no-op elsewhere, or when
    ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_ARENA_MAX`` are set, which then win). glibc raises its mmap threshold
    each time a large block is freed, so the uploads' image buffers (100 KB - 1 MB) and arrays end up in the
    heap, which fragments and is not returned; a fixed threshold keeps them in their own mappings, and fewer
    arenas waste less between threads. Measured: 50 robots x 3 Hz for 60 s on one map, server RSS 189 -> 531 MiB
    under load without, 157 -> 310 MiB (level from 40 s on) with (docs/reliability.md). True when applied."""
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_ARENA_MAX"):
        return False
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(M_ARENA_MAX, ARENA_MAX))
