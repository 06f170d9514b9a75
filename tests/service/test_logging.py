"""Logs: JSON lines with SCARF_LOG_FORMAT=json, every request line carrying its request id."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from scarf_service.logs import JsonFormatter, TextFormatter, request_id_var, setup_logging
from tests.conftest import free_port


@pytest.mark.slow  # a mapping run in a server subprocess
def test_json_lines_carry_request_ids(tmp_path: Path) -> None:
    port = free_port()
    env = {**os.environ, "SCARF_LOG_FORMAT": "json", "SCARF_DATA_DIR": str(tmp_path), "SCARF_PORT": str(port)}
    env.pop("SCARF_API_KEYS", None)
    exe = Path(sys.executable).parent / "scarf"
    proc = subprocess.Popen([str(exe), "serve"], env=env, stderr=subprocess.PIPE, text=True)
    try:
        url = f"http://127.0.0.1:{port}"
        for _ in range(200):
            try:
                httpx.get(f"{url}/healthz", timeout=1)
                break
            except httpx.HTTPError:
                time.sleep(0.05)
        r = httpx.post(f"{url}/v1/maps", json={"name": "logs"}, headers={"X-Request-ID": "req-abc123"})
        assert r.status_code == 201 and r.headers["x-request-id"] == "req-abc123"
        r = httpx.get(f"{url}/v1/maps/nope")
        assert r.status_code == 404
        generated = r.headers["x-request-id"]
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    records = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert records, err
    assert all({"ts", "level", "logger", "msg"} <= set(r) for r in records)
    by_id = {r.get("request_id"): r for r in records if r.get("request_id")}
    assert "req-abc123" in by_id and "POST /v1/maps 201" in by_id["req-abc123"]["msg"]
    assert generated in by_id and "404" in by_id[generated]["msg"]


def test_text_format_is_human_readable() -> None:
    rec = logging.LogRecord("scarf.test", logging.INFO, __file__, 1, "hello %s", ("world",), None)
    token = request_id_var.set("r1")
    try:
        rec.request_id, rec.job_id = "r1", None
        line = TextFormatter().format(rec)
        assert "INFO" in line and "hello world" in line and "request_id=r1" in line
        assert json.loads(JsonFormatter().format(rec))["request_id"] == "r1"
    finally:
        request_id_var.reset(token)
    setup_logging("text", "INFO")  # idempotent: one handler of ours
    setup_logging("text", "INFO")
    assert sum(1 for h in logging.getLogger().handlers if getattr(h, "_scarf", False)) == 1
