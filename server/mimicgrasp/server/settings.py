"""Server settings, from arguments or ``MIMICGRASP_*`` environment variables; read when the
app is created, never at import."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from mimicgrasp.core.parallel import available_cores

REPO_POLICIES = Path(__file__).resolve().parents[3] / "policies"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MIMICGRASP_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(
        1,
        ge=1,
        le=64,
        description="worker processes (more than 1: one SO_REUSEPORT socket each, server/supervisor.py)",
    )
    policies: Path = Field(REPO_POLICIES, description="folder of <name>.onnx policies (+ <name>.md cards)")
    max_concurrency: int = Field(
        default_factory=lambda data: max(1, available_cores() // data["workers"]),
        ge=1,
        description="rollouts at once in each worker (default: the cores shared among the workers)",
    )
    max_queue: int = Field(16, ge=0, description="requests waiting beyond the running ones; past it, 503")
    request_timeout_s: float = Field(30.0, gt=0, description="per-request time limit")
    max_body_bytes: int = Field(16_384, ge=256, description="largest request body accepted")
    cache_entries: int = Field(256, ge=0, description="responses kept in the LRU cache")
    api_key: str | None = Field(None, description="if set, requests need X-API-Key (constant-time compare)")
    cors_origins: list[str] = Field(default_factory=list, description="allowed CORS origins")
    access_log: bool = Field(
        False, description="uvicorn's per-request access log (off: the proxy in front logs requests)"
    )
    retry_after_s: int = Field(1, ge=1, description="Retry-After on 503")
    drain_s: float = Field(
        2.0,
        ge=0,
        le=10,
        description="after SIGTERM, answer /readyz 503 this long before closing the listener",
    )
