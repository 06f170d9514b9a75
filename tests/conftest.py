"""Shared fixtures: a real uvicorn server on loopback, a Redis URL, the 7-Scenes folder."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

SEVEN_SCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """A test that runs a command which sets up logging (``scarf serve``, ``scarf demo``) leaves a root handler on
    its own captured stderr and the root level at INFO: later tests in the process would get other loggers' lines
    (httpx's requests) or "Logging error" tracebacks (the stream closed) in their stderr. Undone after each test."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LiveServer:
    url: str
    app: object
    data_dir: Path
    server: object


@pytest.fixture
def live_server_factory(tmp_path: Path) -> Iterator:
    """Start real uvicorn servers (thread, loopback) with given settings overrides."""
    import uvicorn

    from scarf_service.config import load_settings
    from scarf_service.http.app import create_app

    started: list[tuple[object, threading.Thread]] = []

    def start(**overrides: object) -> LiveServer:
        port = free_port()
        data_dir = overrides.pop("data_dir", tmp_path / f"data-{port}")
        base = {"data_dir": data_dir, "host": "127.0.0.1", "port": port, "api_keys": None, "api_keys_file": None,
                "redis_url": None}
        settings = load_settings(**{**base, **overrides})
        app = create_app(settings)
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, access_log=False))
        th = threading.Thread(target=server.run, daemon=True)
        th.start()
        t_end = time.monotonic() + 20
        while not server.started:
            if time.monotonic() > t_end or not th.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        started.append((server, th))
        return LiveServer(url=f"http://127.0.0.1:{port}", app=app, data_dir=Path(data_dir), server=server)

    yield start
    for server, th in started:
        server.should_exit = True  # type: ignore[attr-defined]
        th.join(15)


@pytest.fixture
def live_server(live_server_factory) -> LiveServer:  # type: ignore[no-untyped-def]
    return live_server_factory()


@pytest.fixture
def redis_url() -> str:
    """The test Redis (started by the test command when none answers); skipped when unreachable."""
    import redis

    url = os.environ.get("SCARF_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
    try:
        redis.Redis.from_url(url, socket_connect_timeout=1).ping()
    except Exception as e:
        if os.environ.get("CI"):
            raise RuntimeError(f"Redis at {url} is required in CI: {e}") from e
        pytest.skip(f"no Redis at {url}: {e}")
    return url


@pytest.fixture
def seven_scenes() -> Path:
    if not (SEVEN_SCENES / "camera-intrinsics.txt").exists():
        pytest.skip("7-Scenes data not present")
    return SEVEN_SCENES


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[[str], Path]]:
    """Mount small real filesystems: ``tmpfs("2m")`` returns a fresh mount point (a tmpfs of that size, so that
    writes fail with ENOSPC); unmounted afterwards. Skips the test without root or ``mount``."""
    mounted: list[Path] = []

    def mount(size: str) -> Path:
        mnt = tmp_path / f"disk-{len(mounted)}"
        mnt.mkdir()
        if os.geteuid() != 0 or shutil.which("mount") is None:
            pytest.skip("mounting a small tmpfs needs root")
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True)
        if res.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs: {res.stderr.decode().strip()}")
        mounted.append(mnt)
        return mnt

    yield mount
    for mnt in mounted:
        subprocess.run(["umount", "-l", str(mnt)], check=False)

