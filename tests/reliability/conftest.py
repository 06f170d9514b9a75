"""Fixtures of the reliability suites: one live uvicorn server (loopback, thread) shared by a module."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import LiveServer, free_port


def start_live_server(data_dir: Path, **overrides: Any) -> tuple[LiveServer, threading.Thread]:
    import uvicorn

    from scarf_service.config import load_settings
    from scarf_service.http.app import create_app

    port = free_port()
    base = {"data_dir": data_dir, "host": "127.0.0.1", "port": port, "api_keys": None, "api_keys_file": None,
            "redis_url": None}
    app = create_app(load_settings(**{**base, **overrides}))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, access_log=False))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    t_end = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > t_end or not th.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    return LiveServer(url=f"http://127.0.0.1:{port}", app=app, data_dir=data_dir, server=server), th


@pytest.fixture(scope="module")
def idle_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A server whose embedded worker does not run (uploads are checked and stored, nothing is processed)."""
    srv, th = start_live_server(tmp_path_factory.mktemp("idle") / "data", embedded_workers=0, max_queue_depth=10_000)
    yield srv
    srv.server.should_exit = True  # type: ignore[attr-defined]
    th.join(15)
