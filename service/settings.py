"""Service settings, read from ``VIIK_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from viik.shipped_models import DEFAULT_MODEL_DIR  # package data: found in a wheel as in a checkout


class Settings(BaseSettings):
    """``VIIK_MODEL_DIR``, ``VIIK_THREADS``, ``VIIK_CACHE_SIZE``, ``VIIK_MAX_BODY_BYTES``,
    ``VIIK_API_KEY``, ``VIIK_MAX_ROUNDS``, ``VIIK_CHECK_PROCESSES``, ``VIIK_LOG_REQUESTS``."""

    model_config = SettingsConfigDict(env_prefix="VIIK_", protected_namespaces=())

    model_dir: Path = Field(DEFAULT_MODEL_DIR, description="directory with model.json and the ONNX files")
    threads: int = Field(2, ge=1, le=64, description="onnxruntime and torch intra-op threads")
    cache_size: int = Field(64, ge=0, le=100_000, description="image-feature cache entries (LRU)")
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024, description="larger request bodies get 413")
    api_key: str | None = Field(None, description="when set, requests need 'Authorization: Bearer <key>'")
    max_rounds: int = Field(8, ge=1, le=64, description="sampling rounds for collision_free_only")
    check_processes: int = Field(2, ge=1, le=64, description="worker processes for the exact (FCL) collision checks")
    log_requests: bool = Field(True, description="one JSON access-log line per request")
