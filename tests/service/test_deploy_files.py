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
    assert set(c["volumes"]) >= {"redis-data", "scarf-data"}


def _workers(c: dict) -> dict[str, dict]:
    return {n: s for n, s in c["services"].items() if s.get("command") == ["worker"]}


def test_compose_api_keys_come_from_a_secret_file() -> None:
    c = _compose()
    api = c["services"]["api"]
    env = api["environment"]
    assert "SCARF_API_KEYS" not in env  # not in the environment (docker inspect, /proc/*/environ)
    assert api["secrets"] == ["scarf_api_keys"]
    assert env["SCARF_API_KEYS_FILE"] == "/run/secrets/scarf_api_keys"
    assert c["secrets"]["scarf_api_keys"]["file"].startswith("./secrets/")
    assert not any("API_KEY" in k for w in _workers(c).values() for k in w["environment"])  # workers need none


def test_compose_healthchecks_check_readiness_and_the_worker_itself() -> None:
    c = _compose()
    api_check = " ".join(c["services"]["api"]["healthcheck"]["test"])
    assert "/readyz" in api_check and "/healthz" not in api_check
    assert f":{c['services']['api']['environment']['SCARF_PORT']}/readyz" in api_check
    workers = _workers(c)
    assert "worker" in workers and len(workers) >= 2
    for name, w in workers.items():
        check = w["healthcheck"]["test"]
        port = str(w["environment"]["SCARF_WORKER_METRICS_PORT"])
        assert int(port) > 0 and w["environment"]["SCARF_HOST"] == "0.0.0.0"  # scrapable from other containers
        assert check[0] == "CMD-SHELL" and len(check) == 2, name
        assert check[1] == f"curl -fsS http://127.0.0.1:{port}/metrics | grep -q '^scarf_worker_up 1'", name
        assert "redis" not in " ".join(check).lower()  # the worker, not its Redis
        assert port in [str(p) for p in w["expose"]]


def test_compose_pins_one_gpu_per_worker_service() -> None:
    workers = _workers(_compose())
    ids: list[str] = []
    for name, w in workers.items():
        [dev] = w["deploy"]["resources"]["reservations"]["devices"]
        assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"]
        assert "count" not in dev and len(dev["device_ids"]) == 1, name  # one GPU each, named
        ids += dev["device_ids"]
        assert w["environment"]["SCARF_DEVICE"] == "cuda"
        assert w["environment"]["SCARF_REDIS_URL"].startswith("redis://redis:")
    assert len(ids) == len(set(ids)), "two worker services share a GPU"
    assert "profiles" not in workers["worker"]  # the default `up` starts one worker
    text = (ROOT / "compose.yaml").read_text()
    assert "device_ids" in text and "--scale worker" in text  # the comment says why not --scale
    readme = (ROOT / "README.md").read_text()
    assert "device_ids" in readme and "secrets/api-keys.txt" in readme and "SCARF_WORKER_METRICS_PORT" in readme


def test_dockerfile_worker_metrics_port_is_exposed_and_health_checked() -> None:
    text = (ROOT / "Dockerfile").read_text()
    port = re.search(r"SCARF_WORKER_METRICS_PORT=(\d+)", text)
    assert port and re.search(rf"^EXPOSE {port.group(1)}$", text, flags=re.M)
    health = text[text.index("HEALTHCHECK"):text.index("ENTRYPOINT")]
    assert "/healthz" in health and "${SCARF_WORKER_METRICS_PORT}/metrics" in health


def test_dockerignore_keeps_the_build_context_small() -> None:
    lines = {ln.strip().rstrip("/") for ln in (ROOT / ".dockerignore").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")}
    assert {".venv", "out", "data", ".git", "weights", "secrets"} <= lines
    assert any("__pycache__" in ln for ln in lines) and ".mypy_cache" in lines and ".pytest_cache" in lines
    # what the Dockerfile copies is not excluded
    copied = re.findall(r"^COPY (?!--from)(.*) \S+$", (ROOT / "Dockerfile").read_text(), flags=re.M)
    for src in " ".join(copied).split():
        assert src not in lines and not any(src.startswith(ln + "/") for ln in lines), src
