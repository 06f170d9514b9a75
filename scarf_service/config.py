"""Service settings: one pydantic-settings object read from ``SCARF_*`` environment variables.

Every setting is documented in the README's configuration table (a test keeps them in sync).
"""

from __future__ import annotations

import difflib
import ipaddress
import logging
import os
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from scarf_service.errors import ConfigError, Loc, validation_message
from scarf_service.jobs.kinds import parse_kinds


def cors_origin_list(text: str) -> list[str]:
    """``"a, b,"`` -> ``["a", "b"]`` (a trailing slash of an origin dropped: browsers send none)."""
    return [o.strip().rstrip("/") for o in text.split(",") if o.strip()]


class Settings(BaseSettings):
    """Service configuration. Sizes in bytes, times in seconds."""

    model_config = SettingsConfigDict(env_prefix="SCARF_", extra="ignore", frozen=True, allow_inf_nan=False)

    data_dir: Path = Field(Path("./data"), description="where maps, keyframes and submaps are stored")
    host: str = Field("127.0.0.1", description="bind address of `scarf serve`")
    port: int = Field(8000, ge=1, le=65535, description="port of `scarf serve`")
    redis_url: str | None = Field(None, description="Redis URL; unset = embedded mode (in-process workers)")
    api_keys: str | None = Field(None, repr=False, description='"tenant:key,tenant:key"; unset = open on loopback only')
    api_keys_file: Path | None = Field(None, description="file with one `tenant:key` a line")
    embedded_workers: int = Field(1, ge=0, le=64, description="worker threads in embedded mode")
    embedded_worker_nice: int = Field(10, ge=0, le=19, description="added to the embedded worker threads' nice "
                                      "value, so that the API's threads in the same process are served first "
                                      "(0: same priority)")
    worker_kinds: str = Field("all", description="job kinds a worker takes: all, or a comma list")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="torch device for the models")
    da3_variant: str = Field("da3-small", description="Depth Anything 3 variant")
    da3_weights: Path | None = Field(None, description="directory with DA3 config.json + model.safetensors")
    lightglue_weights: Path | None = Field(None, description="directory with DISK + LightGlue state dicts")
    log_format: Literal["text", "json"] = Field("text", description="log line format")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", description="log level")
    max_image_pixels: int = Field(4096 * 4096, ge=1, description="largest image or depth (pixels)")
    max_part_bytes: int = Field(25 * 1024 * 1024, ge=1, description="largest upload part (bytes)")
    max_queue_depth: int = Field(64, ge=1, description="depth + submap jobs queued and not started (all maps of "
                                 "the server) at which keyframe uploads are refused with 503 and Retry-After; "
                                 "distributed mode: counted from Redis at most every 0.25 s")
    job_timeout_s: float = Field(600.0, gt=0, description="a job running longer is considered lost")
    visibility_timeout_s: float = Field(60.0, gt=0, description="redelivery delay for unacknowledged jobs")
    job_retries: int = Field(3, ge=0, le=20, description="retries of a failing job before it is failed")
    reconcile_interval_s: float = Field(30.0, ge=0, description="seconds between reconciliation passes (lost "
                                        "jobs re-enqueued, transient failures retried); 0 = at start-up only")
    min_free_bytes: int = Field(128 * 1024 * 1024, ge=0, description="free storage kept for processing: below "
                                "it uploads get 507, readiness fails and transiently failed submaps wait")
    tenant_max_maps: int = Field(1000, ge=0, description="maps per tenant (429 beyond); 0 = no limit")
    tenant_max_keyframes: int = Field(0, ge=0, description="keyframes per tenant (429 beyond); 0 = no limit")
    tenant_max_bytes: int = Field(0, ge=0, description="stored bytes per tenant (507 beyond); 0 = no limit")
    worker_stale_s: float = Field(60.0, gt=0, description="distributed mode: readiness needs a worker heartbeat "
                                  "younger than this")
    cors_origins: str | None = Field(None, description="comma list of origins allowed by CORS (`*` = any, "
                                     "`https://a.example,https://b.example`); unset = no CORS headers")
    gzip_min_bytes: int = Field(1024, ge=0, description="JSON and text responses of at least this many bytes are "
                                "gzip-compressed for clients that accept it (never the file downloads); 0 = off")
    worker_metrics_port: int = Field(0, ge=0, le=65535, description="port of the Prometheus `/metrics` that `scarf "
                                     "worker` serves on SCARF_HOST; 0 = none")

    @field_validator("redis_url")
    @classmethod
    def _check_redis(cls, v: str | None) -> str | None:
        if v in (None, ""):
            return None
        if not v.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("must start with redis://, rediss:// or unix://")
        return v

    @field_validator("cors_origins")
    @classmethod
    def _check_origins(cls, v: str | None) -> str | None:
        if v is None or not v.strip():
            return None
        for origin in cors_origin_list(v):
            if origin != "*" and not origin.startswith(("http://", "https://")):
                raise ValueError(f"{origin!r} is not an origin (`*` or scheme://host[:port])")
        return v

    @field_validator("worker_kinds")
    @classmethod
    def _check_kinds(cls, v: str) -> str:
        parse_kinds(v)
        return ",".join(k.strip() for k in v.split(",") if k.strip())

    @field_validator("api_keys")
    @classmethod
    def _check_keys(cls, v: str | None) -> str | None:
        if v in (None, ""):
            return None
        parse_api_keys(v)
        return v

    @property
    def embedded(self) -> bool:
        """True when no Redis is configured: the API process runs the workers itself."""
        return self.redis_url is None

    def kinds(self) -> set[str]:
        """The job kinds a worker takes (``worker_kinds`` parsed)."""
        return parse_kinds(self.worker_kinds)

    def cors_list(self) -> list[str]:
        """The CORS origins (``cors_origins`` parsed); empty = CORS off."""
        return cors_origin_list(self.cors_origins or "")

    def tenant_keys(self) -> dict[str, str]:
        """API key -> tenant, from SCARF_API_KEYS and SCARF_API_KEYS_FILE."""
        keys: dict[str, str] = {}
        if self.api_keys:
            keys.update(parse_api_keys(self.api_keys))
        if self.api_keys_file:
            try:
                text = self.api_keys_file.read_text()
            except OSError as e:
                raise ConfigError(f"SCARF_API_KEYS_FILE: cannot read {self.api_keys_file}: {e}") from e
            lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
            from_file = parse_api_keys(",".join(lines), source="SCARF_API_KEYS_FILE")
            clash = sorted({keys[k] for k in from_file if k in keys and keys[k] != from_file[k]})
            if clash:
                raise ConfigError(f"SCARF_API_KEYS_FILE gives a key of tenant(s) {clash} in SCARF_API_KEYS to "
                                  "another tenant; every key must name one tenant")
            keys.update(from_file)
        return keys

    def is_loopback(self) -> bool:
        host = self.host.strip("[]")
        if host == "localhost":
            return True
        try:
            return ipaddress.ip_address(host).is_loopback
        except ValueError:
            return False


def parse_api_keys(text: str, source: str = "SCARF_API_KEYS") -> dict[str, str]:
    """``"tenant:key,tenant:key"`` -> {key: tenant}. Raises ValueError naming ``source`` and the entry's position,
    never its text (an entry without its colon may be a bare key). One key given to two tenants is refused."""
    out: dict[str, str] = {}
    for pos, item in enumerate(text.split(","), start=1):
        item = item.strip()
        if not item:
            continue
        tenant, sep, key = item.partition(":")
        tenant, key = tenant.strip(), key.strip()
        if not sep or not tenant or not key:
            raise ValueError(f"{source}: entry {pos} is not of the form tenant:key (its text is not shown: it may "
                             "hold a secret)")
        if key in out and out[key] != tenant:
            raise ValueError(f"{source}: entry {pos} gives tenant {tenant!r} a key that tenant {out[key]!r} already "
                             "has; every key must name one tenant")
        out[key] = tenant
    return out


def load_settings(**overrides: Any) -> Settings:
    """Read settings from the environment; a bad value raises ConfigError naming the variable."""
    try:
        return Settings(**overrides)
    except ValidationError as e:
        def env_var(loc: Loc) -> str:
            return f"SCARF_{str(loc[0]).upper() if loc else '?'}"

        raise ConfigError("invalid configuration: " + validation_message(e.errors(), env_var)) from None


ENV_PREFIX = "SCARF_"
#: ``SCARF_*`` variables that are read elsewhere, not settings: the replay's API key, the test Redis and the test
#: command's worker count, the setup script's torch version, compose.yaml's host folder of model weights, the
#: benchmarks' data, cache and commit, the sizes of the long reliability suites (docs/reliability.md).
OTHER_ENV_VARS = frozenset({"SCARF_API_KEY", "SCARF_TEST_REDIS_URL", "SCARF_TEST_WORKERS", "SCARF_TORCH_VERSION",
                            "SCARF_WEIGHTS_DIR", "SCARF_7SCENES", "SCARF_WORLD_CACHE", "SCARF_BENCH_COMMIT",
                            "SCARF_FAULT_TRIALS", "SCARF_FAULT_SEED", "SCARF_FAULT_REPORT", "SCARF_FUZZ_SCALE",
                            "SCARF_FUZZ_FAILURES", "SCARF_LOAD_SECONDS", "SCARF_LOAD_ROBOTS", "SCARF_LOAD_RATE_HZ"})


def setting_env_vars() -> list[str]:
    """The environment variable of every setting (``SCARF_DATA_DIR``, ...)."""
    return sorted(ENV_PREFIX + name.upper() for name in Settings.model_fields)


def unknown_env_vars(environ: Mapping[str, str] | None = None) -> list[tuple[str, str | None]]:
    """``SCARF_*`` variables that are neither a setting nor one of ``OTHER_ENV_VARS`` (the settings ignore them,
    so a misspelt one silently changes nothing), each with the closest known name (difflib) or None."""
    env = os.environ if environ is None else environ
    known = setting_env_vars() + sorted(OTHER_ENV_VARS)
    suffixes = {k.removeprefix(ENV_PREFIX): k for k in known}
    out: list[tuple[str, str | None]] = []
    for name in sorted(env):
        upper = name.upper()  # the settings read names case-insensitively
        if not upper.startswith(ENV_PREFIX) or upper in known:
            continue
        # compared without the prefix that every name shares (it would make any two names look alike)
        close = difflib.get_close_matches(upper.removeprefix(ENV_PREFIX), list(suffixes), n=1, cutoff=0.6)
        out.append((name, suffixes[close[0]] if close else None))
    return out


def warn_unknown_env(environ: Mapping[str, str] | None = None, logger: logging.Logger | None = None) -> list[str]:
    """Log (and return) one warning per unknown ``SCARF_*`` variable; called at the start of ``scarf serve`` and
    ``scarf worker``."""
    logger = logger or logging.getLogger("scarf.config")
    lines = []
    for name, close in unknown_env_vars(environ):
        hint = f"; did you mean {close}?" if close else ""
        lines.append(f"{name} is not a scarf setting and is ignored{hint}")
        logger.warning(lines[-1])
    return lines


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings (read once)."""
    return load_settings()
