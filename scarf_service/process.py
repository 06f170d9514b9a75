"""Process-wide tuning done once at start-up by every `scarf` command (before the work starts)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from typing import Any

M_ARENA_MAX = -8  # glibc mallopt parameter (malloc.h)
ARENA_MAX = 2  # malloc arenas (glibc's default is 8 per core)
TRIM_INTERVAL_S = 5.0  # how often a long-running process hands its free heap pages back (malloc_trim)


def _libc() -> Any | None:
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        libc = ctypes.CDLL(name)
        libc.mallopt  # noqa: B018 - glibc only
        libc.malloc_trim  # noqa: B018
    except (OSError, AttributeError):
        return None
    return libc


def tune_allocator() -> bool:
    """Fewer malloc arenas, so that threads waste less memory between them (glibc only; a no-op elsewhere or
    when ``MALLOC_ARENA_MAX`` is set, which then wins). glibc's sliding mmap threshold is kept: a fixed one
    (128 KiB, used from 12-18 04:39 to 08:00) makes every image-sized temporary of the engine a fresh mapping,
    and page faults doubled the CPU of a submap (fusion 70 -> 100 ms, the tilt depth correction 195 -> 540 ms,
    minor faults 19 k -> 513 k per run; docs/benchmarks.md, "Cost per 6-frame submap"). The heap's free
    pages go back to the system through ``start_trimming`` instead. True when applied."""
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    libc = _libc()
    return bool(libc is not None and libc.mallopt(M_ARENA_MAX, ARENA_MAX))


PR_SET_NAME = 15  # prctl option (linux/prctl.h): the calling thread's name, 15 bytes at most


def name_os_thread(name: str) -> bool:
    """Give the calling thread ``name`` (first 15 bytes) at the OS level, as ``top -H``, ``ps -L`` and
    ``/proc/<pid>/task/<tid>/comm`` show it; threads it starts later (OpenMP, torch) inherit the name. Linux
    only; True when applied."""
    libc = _libc()
    if libc is None or not hasattr(libc, "prctl"):
        return False
    return bool(libc.prctl(PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0) == 0)


def lower_os_thread_priority(increment: int) -> bool:
    """Raise the calling thread's nice value by ``increment`` (Linux: nice is per thread, and the threads it
    starts later, OpenMP and torch pools included, inherit it), so that the scheduler serves the process's
    other threads first when the cores are busy. True when applied; ``increment <= 0`` does nothing."""
    if increment <= 0 or not hasattr(os, "setpriority"):
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    except OSError:
        return False
    return True


def trim_heap() -> bool:
    """Return the free pages inside the heap to the system now (``malloc_trim(0)``); True if any were."""
    libc = _libc()
    return bool(libc is not None and libc.malloc_trim(0))


class Trimmer:
    """The background thread of ``start_trimming``; ``stop()`` ends it."""

    def __init__(self, libc: Any, interval_s: float) -> None:
        self._stop = threading.Event()
        self.passes = 0
        self.thread = threading.Thread(target=self._loop, args=(libc, interval_s), name="scarf-malloc-trim",
                                       daemon=True)
        self.thread.start()

    def _loop(self, libc: Any, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            libc.malloc_trim(0)
            self.passes += 1

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)


def start_trimming(interval_s: float = TRIM_INTERVAL_S) -> Trimmer | None:
    """A daemon thread that calls ``malloc_trim(0)`` every ``interval_s`` seconds, for long-running servers
    and workers: the uploads' image buffers (100 KB - 1 MB) and the engine's arrays free holes in the heap
    that glibc would otherwise keep, so a server's memory crept up under load (50 robots x 3 Hz for 60 s:
    189 -> 531 MiB without any tuning, docs/reliability.md). None where glibc is not the allocator."""
    libc = _libc()
    return None if libc is None else Trimmer(libc, interval_s)
