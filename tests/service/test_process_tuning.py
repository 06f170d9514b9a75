"""Process-wide allocator tuning of the `scarf` commands: fewer arenas, and free heap pages handed back."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from scarf_service.process import _libc

GLIBC = _libc() is not None

FRAGMENT_AND_TRIM = textwrap.dedent("""
    import json
    from scarf_service.process import trim_heap

    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096 / 2**20

    base = rss_mb()
    blocks = [bytearray(100_000) for _ in range(3000)]  # 300 MB of upload-sized buffers in the heap
    keep = blocks[1::50]  # one in 50 stays alive: the heap cannot shrink from its top
    del blocks
    before = rss_mb()
    trimmed = trim_heap()
    print(json.dumps({"base": base, "before": before, "after": rss_mb(), "trimmed": trimmed, "kept": len(keep)}))
""")


@pytest.mark.skipif(not GLIBC, reason="glibc's allocator only")
def test_trim_returns_the_free_holes_of_a_fragmented_heap() -> None:
    import json

    out = subprocess.run([sys.executable, "-c", FRAGMENT_AND_TRIM], capture_output=True, text=True, check=True,
                         env={"MALLOC_ARENA_MAX": "2", "PATH": "/usr/bin:/bin"})
    r = json.loads(out.stdout)
    assert r["before"] - r["base"] > 200  # freed, but still resident: the live blocks pin the heap
    assert r["trimmed"]
    assert r["after"] < r["before"] - 200  # malloc_trim handed the holes back


@pytest.mark.skipif(not GLIBC, reason="glibc's allocator only")
def test_trimming_thread_runs_in_the_background() -> None:
    import time

    from scarf_service.process import start_trimming

    t = start_trimming(interval_s=0.01)
    assert t is not None and t.thread.daemon
    deadline = time.monotonic() + 10
    while t.passes < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    t.stop()
    assert t.passes >= 3 and not t.thread.is_alive()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_a_lowered_thread_and_the_threads_it_starts_run_niced_the_others_not() -> None:
    import os
    import threading

    from scarf_service.process import lower_os_thread_priority

    main = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen: dict[str, int] = {}

    def child() -> None:
        seen["child"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    def worker() -> None:
        seen["applied"] = int(lower_os_thread_priority(3))
        seen["worker"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        t = threading.Thread(target=child)
        t.start()
        t.join()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"applied": 1, "worker": min(19, main + 3), "child": min(19, main + 3)}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main  # the calling thread only
    assert not lower_os_thread_priority(0)
