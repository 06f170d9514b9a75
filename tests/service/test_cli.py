"""CLI wiring: the `scarf` entry point and its subcommands."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from scarf_service import __version__
from scarf_service.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[2]
SUBCOMMANDS = {"serve", "worker", "replay", "status", "download", "trajectory", "demo", "map", "eval", "bench",
               "openapi", "version"}


def test_entry_point_is_installed() -> None:
    exe = Path(sys.executable).parent / "scarf"
    assert exe.exists(), "the setup must create .venv/bin/scarf"
    out = subprocess.run([str(exe), "version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"scarf {__version__}"


def test_parser_has_every_subcommand() -> None:
    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "command")
    assert set(sub.choices) >= SUBCOMMANDS  # type: ignore[arg-type]
    for name in SUBCOMMANDS:
        with pytest.raises(SystemExit) as e:
            p.parse_args([name, "--help"])
        assert e.value.code == 0


def test_worker_without_redis_explains(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("SCARF_REDIS_URL", raising=False)
    assert main(["worker"]) == 2
    assert "SCARF_REDIS_URL" in capsys.readouterr().err


def test_serve_refuses_open_non_loopback(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                         tmp_path: Path) -> None:
    monkeypatch.delenv("SCARF_API_KEYS", raising=False)
    monkeypatch.delenv("SCARF_API_KEYS_FILE", raising=False)
    assert main(["serve", "--host", "0.0.0.0", "--data-dir", str(tmp_path)]) == 2
    assert "without API keys" in capsys.readouterr().err


def test_openapi_command_prints_the_contract(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["openapi"]) == 0
    assert '"/v1/maps"' in capsys.readouterr().out
