"""Service settings, read from ``VIIK_*`` environment variables.

Bad values stop the service at start-up with one line naming the variable
(:func:`load_settings`); unknown ``VIIK_*`` variables are reported, since a misspelt one
would otherwise be ignored silently.

Example:
    >>> Settings(threads=1).max_in_flight
    2
    >>> unknown_variables({"VIIK_THREDS": "2", "VIIK_THREADS": "2", "HOME": "/"})
    ['VIIK_THREDS']
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from viik.shipped_models import DEFAULT_MODEL_DIR  # package data: found in a wheel as in a checkout

__all__ = ["Settings", "SettingsError", "load_settings", "unknown_variables"]


class SettingsError(ValueError):
    """A setting is invalid; the message is one line naming the ``VIIK_*`` variable."""


class Settings(BaseSettings):
    """Every ``VIIK_*`` variable (README, "Settings")."""

    model_config = SettingsConfigDict(env_prefix="VIIK_", protected_namespaces=(), extra="forbid")

    model_dir: Path = Field(DEFAULT_MODEL_DIR, description="directory with model.json and the ONNX files")
    rig: Path | None = Field(None, description="a rig file (JSON, the model card's rig format; `viik rig` makes "
                                               "one): the cameras of requests that send no rig (default: the "
                                               "model's)")
    threads: int = Field(2, ge=1, le=64, description="onnxruntime intra-op threads")
    providers: str = Field("CPUExecutionProvider", description="onnxruntime execution providers in order of "
                                                               "preference, comma-separated (e.g. "
                                                               "CUDAExecutionProvider,CPUExecutionProvider)")
    cache_size: int = Field(64, ge=0, le=100_000, description="image-code cache entries (LRU)")
    cache_bytes: int = Field(256 * 1024 * 1024, ge=0, description="image-code cache: most bytes it may hold")
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024, description="larger request bodies get 413")
    api_key: str | None = Field(None, description="when set, requests need 'Authorization: Bearer <key>'")
    max_rounds: int = Field(8, ge=1, le=64, description="sampling rounds for collision_free_only")
    check_processes: int = Field(2, ge=1, le=64, description="worker processes for the exact (FCL) collision checks")
    pin_check_workers: bool = Field(False, description="pin each check worker to its own CPU (a machine given to "
                                                       "viik; off where other work shares the CPUs)")
    log_requests: bool = Field(True, description="one JSON access-log line per request")
    max_request_solutions: int = Field(20_000, ge=1, le=640_000,
                                       description="budget of one request: poses x num_solutions")
    default_deadline_ms: int = Field(10_000, ge=1, description="deadline of a request that names none")
    max_deadline_ms: int = Field(60_000, ge=1, description="the longest deadline a request may ask for")
    max_in_flight: int = Field(2, ge=1, le=256, description="solve requests computed at once")
    max_queue: int = Field(8, ge=0, le=10_000, description="solve requests waiting; beyond, 503 with Retry-After")
    body_timeout_s: float = Field(10.0, gt=0, le=600, description="longest wait for the next chunk of a request body")
    keep_alive_s: float = Field(5.0, gt=0, le=600, description="idle keep-alive connections are closed after this")
    max_connections: int = Field(256, ge=4, le=100_000, description="open connections; beyond, uvicorn answers 503")
    shutdown_timeout_s: float = Field(10.0, gt=0, le=600, description="on SIGTERM, in-flight requests get this long")
    drain_s: float = Field(0.0, ge=0, le=600, description="on SIGTERM, /v1/readyz answers 503 for this long while "
                                                        "requests are still served, before the server stops "
                                                        "accepting (a load balancer's health checks take the "
                                                        "replica out first)")
    gzip_min_bytes: int = Field(4096, ge=0, description="responses at least this large are gzipped for clients "
                                                        "that accept it (0: never)")
    gzip_loopback: bool = Field(False, description="gzip for clients on loopback too (by default only for remote "
                                                   "ones: on loopback it only adds latency)")
    allowed_hosts: str = Field("localhost,127.0.0.1,::1",
                               description="comma-separated Host header values accepted ('*': any)")

    @field_validator("api_key")
    @classmethod
    def _key(cls, v: str | None) -> str | None:
        if v is not None and not v.strip():
            raise ValueError("is empty: unset it to serve without authentication, or set a real key")
        return v

    @property
    def provider_list(self) -> tuple[str, ...]:
        return tuple(p.strip() for p in self.providers.split(",") if p.strip())

    def host_allowed(self, host: str) -> bool:
        """Whether a Host header (with or without port) is in :attr:`allowed_hosts`."""
        allowed = {h.strip().lower() for h in self.allowed_hosts.split(",") if h.strip()}
        if "*" in allowed:
            return True
        name = host.strip().lower()
        if name.startswith("["):                    # [::1]:8000
            name = name[1:].split("]", 1)[0]
        elif name.count(":") == 1:                  # localhost:8000
            name = name.split(":", 1)[0]
        return name in allowed


def unknown_variables(environ: dict[str, str] | None = None) -> list[str]:
    """``VIIK_*`` variables that name no setting (misspelt ones, typically)."""
    environ = os.environ if environ is None else environ
    known = {f"VIIK_{name.upper()}" for name in Settings.model_fields}
    # Variables of the test harness and the tools, not of the service.
    known |= {"VIIK_TEST_MODEL_DIR"}
    return sorted(k for k in environ if k.startswith("VIIK_") and k not in known)


def load_settings(**overrides) -> Settings:
    """Settings from the environment (and ``overrides``), or :class:`SettingsError` in one line."""
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        e = exc.errors()[0]
        name = "VIIK_" + "_".join(str(p) for p in e["loc"]).upper()
        raise SettingsError(f"{name}: {e['msg']}") from None
