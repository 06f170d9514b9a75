"""A `scarf serve` subprocess for the benchmarks that measure the service from outside (service, runtime)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data_dir: Path, port: int, timeout_s: float = 90, **env: str) -> subprocess.Popen:
    """`scarf serve` on 127.0.0.1:``port`` over ``data_dir`` (embedded mode, open, no workers unless ``env``
    says otherwise: ``SCARF_*`` overrides); returns once ``/healthz`` answers 200."""
    import httpx

    full = {**os.environ, "SCARF_DATA_DIR": str(data_dir), "SCARF_PORT": str(port), "SCARF_HOST": "127.0.0.1",
            "SCARF_EMBEDDED_WORKERS": "0", "SCARF_LOG_LEVEL": "WARNING"}
    for k in ("SCARF_API_KEYS", "SCARF_API_KEYS_FILE", "SCARF_REDIS_URL"):
        full.pop(k, None)
    full.update(env)  # (``SCARF_REDIS_URL`` here: distributed mode; ``PYTHONPATH``: another checkout's server)
    # ``python -m`` puts the working directory first on sys.path: with another checkout on PYTHONPATH, start in
    # it, or the checkout the benchmark runs from would shadow it
    cwd = env["PYTHONPATH"].split(os.pathsep)[0] if env.get("PYTHONPATH") else None
    proc = subprocess.Popen([sys.executable, "-m", "scarf_service.cli", "serve"], env=full, cwd=cwd)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        if proc.poll() is not None:
            raise RuntimeError(f"scarf serve exited during start-up (exit code {proc.returncode})")
        time.sleep(0.1)
    stop_server(proc)
    raise RuntimeError(f"scarf serve did not answer within {timeout_s:.0f} s")


def stop_server(proc: subprocess.Popen, timeout_s: float = 15) -> None:
    """SIGTERM (graceful shutdown), SIGKILL after ``timeout_s``."""
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
