"""LocalStorage locks: exclusive across threads and processes, with a bounded number of open lock files."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from scarf_service.storage import local
from scarf_service.storage.local import LocalStorage


def test_lock_files_are_bounded_and_a_held_lock_survives_eviction(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(local, "MAX_OPEN_LOCKS", 4)
    st = LocalStorage(tmp_path)
    inside = threading.Event()
    release = threading.Event()
    order: list[str] = []

    def hold() -> None:
        with st.lock("map-held"):
            inside.set()
            release.wait(10)
            order.append("holder out")

    t = threading.Thread(target=hold)
    t.start()
    assert inside.wait(10)
    for i in range(20):  # many other lock names: idle lock files are closed, the held one is not
        with st.lock(f"map-{i}"):
            pass
    assert len(st._locks) <= 4 + 1 and "map-held" in st._locks

    def contender() -> None:
        with st.lock("map-held"):
            order.append("contender in")

    c = threading.Thread(target=contender)
    c.start()
    time.sleep(0.2)
    assert order == []  # still exclusive after all that eviction
    release.set()
    t.join(10)
    c.join(10)
    assert order == ["holder out", "contender in"]


def test_lock_is_exclusive_across_processes(tmp_path: Path) -> None:
    st = LocalStorage(tmp_path / "data")
    got = tmp_path / "child-got-the-lock"
    code = ("import sys, pathlib; from scarf_service.storage.local import LocalStorage; "
            "st = LocalStorage(sys.argv[1])\nwith st.lock('shared/map'): pathlib.Path(sys.argv[2]).touch()")
    with st.lock("shared/map"):
        child = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "data"), str(got)])
        time.sleep(1.5)
        assert not got.exists()  # the child waits for the lock this process holds
    assert child.wait(60) == 0
    assert got.exists()
