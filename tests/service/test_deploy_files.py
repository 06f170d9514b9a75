"""Dockerfile and compose.yaml agree with the settings and the entry points (no Docker engine here)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml

from scarf_service.cli import build_parser
from scarf_service.config import Settings

ROOT = Path(__file__).resolve().parents[2]
ENV_NAMES = {f"SCARF_{n.upper()}" for n in Settings.model_fields}


def _compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def test_dockerfile_is_multistage_nonroot_with_healthcheck() -> None:
    text = (ROOT / "Dockerfile").read_text()
    stages = re.findall(r"^FROM\s+\S+\s+AS\s+(\w+)", text, flags=re.M)
    assert stages == ["builder", "runtime"]
    assert re.search(r"^ARG VARIANT=cpu", text, flags=re.M) and "cuda" in text
    users = re.findall(r"^USER\s+(\S+)", text, flags=re.M)
    assert users and users[-1] not in ("root", "0")
    assert re.search(r"^HEALTHCHECK .*\n?.*?/healthz", text, flags=re.M)
    assert re.search(r'^ENTRYPOINT \["scarf"\]', text, flags=re.M)
    cmd = re.search(r'^CMD \["(\w+)"\]', text, flags=re.M)
    assert cmd and cmd.group(1) in build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    envs = set(re.findall(r"\b(SCARF_[A-Z0-9_]+)=", text))
    assert envs <= ENV_NAMES, envs - ENV_NAMES
    port = re.search(r"SCARF_PORT=(\d+)", text)
    assert port and re.search(rf"^EXPOSE {port.group(1)}$", text, flags=re.M)
    assert "weights" not in re.findall(r"^COPY .*", text, flags=re.M).__str__()  # no weights baked in
    assert "torch==${TORCH_VERSION}" in text


def test_dockerfile_installs_the_declared_package() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["scarf"] == "scarf_service.cli:main"
    assert "depth-anything-3==0.1.1" in (ROOT / "Dockerfile").read_text()


def test_compose_services_agree_with_settings() -> None:
    c = _compose()
    svcs = c["services"]
    assert {"redis", "api", "worker"} <= set(svcs)
    assert "--appendonly" in svcs["redis"]["command"] and "yes" in svcs["redis"]["command"]
    assert any(v.endswith(":/data") for v in svcs["redis"]["volumes"])
    for name in ("api", "worker"):
        env = svcs[name]["environment"]
        assert set(env) <= ENV_NAMES, set(env) - ENV_NAMES
        assert env["SCARF_REDIS_URL"].startswith("redis://redis:")
        assert env["SCARF_DATA_DIR"] == "/data"
        assert any(v.split(":")[0] == "scarf-data" and v.split(":")[1] == "/data" for v in svcs[name]["volumes"])
        assert "healthcheck" in svcs[name]
        assert svcs[name]["depends_on"]["redis"]["condition"] == "service_healthy"
        assert svcs[name]["command"][0] in build_parser()._subparsers._group_actions[0].choices  # type: ignore
    assert svcs["api"]["command"] == ["serve"] and svcs["worker"]["command"] == ["worker"]
    port = str(svcs["api"]["environment"]["SCARF_PORT"])
    assert f"{port}:{port}" in svcs["api"]["ports"]
    assert "SCARF_API_KEYS" in svcs["api"]["environment"]  # a non-loopback bind needs keys
    gpu = svcs["worker"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert gpu["driver"] == "nvidia" and "gpu" in gpu["capabilities"]
    assert set(c["volumes"]) >= {"redis-data", "scarf-data"}
