"""Settings: defaults, environment variables, clear errors naming the variable."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from scarf_service.config import Settings, load_settings, parse_api_keys
from scarf_service.errors import ConfigError

README = Path(__file__).resolve().parents[2] / "README.md"


def test_defaults_are_embedded_and_loopback(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(__import__("os").environ):
        if k.startswith("SCARF_"):
            monkeypatch.delenv(k)
    s = load_settings()
    assert s.embedded and s.redis_url is None
    assert s.is_loopback()
    assert s.tenant_keys() == {}
    assert s.kinds() == {"depth", "submap", "map", "assemble"}


def test_environment_is_read(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("SCARF_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("SCARF_PORT", "9123")
    monkeypatch.setenv("SCARF_REDIS_URL", "redis://127.0.0.1:6379/3")
    monkeypatch.setenv("SCARF_API_KEYS", "fleetA:keyA, fleetB:keyB")
    monkeypatch.setenv("SCARF_WORKER_KINDS", "depth,submap")
    s = load_settings()
    assert s.data_dir == tmp_path and s.port == 9123 and not s.embedded
    assert s.tenant_keys() == {"keyA": "fleetA", "keyB": "fleetB"}
    assert s.kinds() == {"depth", "submap"}


@pytest.mark.parametrize(
    ("var", "value"),
    [("SCARF_PORT", "not-a-port"), ("SCARF_PORT", "70000"), ("SCARF_REDIS_URL", "http://x"),
     ("SCARF_DEVICE", "tpu"), ("SCARF_LOG_FORMAT", "xml"), ("SCARF_WORKER_KINDS", "depth,coffee"),
     ("SCARF_API_KEYS", "no-colon-here"), ("SCARF_EMBEDDED_WORKERS", "-1"),
     # inf passed gt=0: a visibility timeout of inf never redelivers a killed worker's job (hostile test)
     ("SCARF_VISIBILITY_TIMEOUT_S", "inf"), ("SCARF_JOB_TIMEOUT_S", "inf"), ("SCARF_WORKER_STALE_S", "Infinity"),
     ("SCARF_RECONCILE_INTERVAL_S", "inf")],
)
def test_bad_values_name_the_variable(monkeypatch: pytest.MonkeyPatch, var: str, value: str) -> None:
    monkeypatch.setenv(var, value)
    with pytest.raises(ConfigError, match=var):
        load_settings()


def test_keys_file(tmp_path: Path) -> None:
    f = tmp_path / "keys"
    f.write_text("# fleet keys\nalpha:k1\n\nbeta:k2\n")
    s = load_settings(api_keys_file=f, api_keys=None)
    assert s.tenant_keys() == {"k1": "alpha", "k2": "beta"}
    with pytest.raises(ConfigError, match="SCARF_API_KEYS_FILE"):
        load_settings(api_keys_file=tmp_path / "missing", api_keys=None).tenant_keys()


def test_parse_api_keys_refuses_empty_parts() -> None:
    with pytest.raises(ValueError, match="tenant:key"):
        parse_api_keys("a:")


def test_every_setting_is_documented_in_the_readme() -> None:
    text = README.read_text()
    table = set(re.findall(r"^\| `(SCARF_[A-Z0-9_]+)` \|", text, flags=re.M))
    fields = {f"SCARF_{n.upper()}" for n in Settings.model_fields}
    assert fields == table, f"missing in README: {fields - table}; stale in README: {table - fields}"


def test_cli_reports_bad_settings(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from scarf_service.cli import main

    monkeypatch.setenv("SCARF_PORT", "zero")
    assert main(["serve"]) == 2
    assert "SCARF_PORT" in capsys.readouterr().err
