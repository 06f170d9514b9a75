"""Fixtures of the reliability suites: a real `scarf serve` process (loopback) shared by a module.

A separate process rather than a uvicorn thread inside pytest: hostile input makes the server hit errors (a
RecursionError in the JSON decoder) that would otherwise happen inside the test process itself."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import LiveServer, free_port
from tests.service.test_distributed_support import ROOT, scarf_cmd, wait_healthy


def start_scarf_serve(data_dir: Path, log: Path, **settings: str) -> tuple[LiveServer, subprocess.Popen]:
    """`scarf serve` in the embedded mode on a free loopback port, with ``SCARF_*`` ``settings``."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SCARF_")}
    env.update({"SCARF_DATA_DIR": str(data_dir), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
                **{f"SCARF_{k.upper()}": v for k, v in settings.items()}})
    with open(log, "wb") as f:
        proc = subprocess.Popen([*scarf_cmd(), "serve", "--host", "127.0.0.1", "--port", str(port)], cwd=ROOT,
                                env=env, stdout=f, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, lambda: proc.poll() is None,
                     lambda: f"scarf serve did not start:\n{log.read_text(errors='replace')[-3000:]}")
    except RuntimeError:
        proc.kill()
        raise
    return LiveServer(url=url, app=None, data_dir=data_dir, server=proc), proc


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


@pytest.fixture(scope="module")
def idle_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A server whose embedded worker does not run (uploads are checked and stored, nothing is processed)."""
    tmp = tmp_path_factory.mktemp("idle")
    srv, proc = start_scarf_serve(tmp / "data", tmp / "serve.log", embedded_workers="0", max_queue_depth="10000")
    yield srv
    stop(proc)
