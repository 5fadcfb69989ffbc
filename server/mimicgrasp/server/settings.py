"""Server settings, from arguments or ``MIMICGRASP_*`` environment variables; read when the
app is created, never at import."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from mimicgrasp.core.parallel import available_cores

REPO_POLICIES = Path(__file__).resolve().parents[3] / "policies"
# Where uploaded meshes are kept unless MIMICGRASP_OBJECTS_DIR says (docs/DEPLOY.md "Mesh store").
DEFAULT_OBJECTS_DIR = Path.home() / ".cache" / "mimicgrasp" / "objects"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MIMICGRASP_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    policies: Path = Field(
        REPO_POLICIES,
        description="folder of <name>.onnx policies (+ <name>.onnx.sha256 digests, <name>.md cards)",
    )
    max_concurrency: int = Field(
        default_factory=lambda: available_cores(),
        ge=1,
        description="rollouts at once (default: the cores this process may use)",
    )
    max_queue: int = Field(16, ge=0, description="requests waiting beyond the running ones; past it, 503")
    request_timeout_s: float = Field(30.0, gt=0, description="per-request time limit")
    max_body_bytes: int = Field(16_384, ge=256, description="largest request body accepted")
    cache_bytes: int = Field(64 << 20, ge=0, description="bytes of responses kept in the cache (0: no cache)")
    # Uploaded meshes (docs/API.md "Meshes", docs/DEPLOY.md "Mesh store").
    objects_dir: Path = Field(
        DEFAULT_OBJECTS_DIR, description="folder of uploaded meshes (content-addressed; keep it on a volume)"
    )
    objects_bytes: int = Field(
        512 << 20,
        ge=1 << 20,
        description="bytes of stored meshes at most; past it the least recently used go",
    )
    mesh_max_bytes: int = Field(16 << 20, ge=1024, description="largest mesh upload (413 past it)")
    mesh_max_faces: int = Field(
        50_000, ge=100, description="most triangles a mesh keeps; more are decimated to this many"
    )
    mesh_decompose_s: float = Field(
        30.0, gt=0, description="time limit (wall clock) of a non-convex mesh's convex decomposition"
    )
    mesh_max_hulls: int = Field(16, ge=1, le=64, description="most convex pieces a mesh is simulated as")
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
    # The connection limits of server/protocol.py (docs/RELIABILITY.md "Connections").
    head_timeout_s: float = Field(
        10.0, gt=0, description="request line and headers must arrive within this (else 408, closed)"
    )
    body_timeout_s: float = Field(10.0, gt=0, description="the body must arrive within this (else 408)")
    keep_alive_s: int = Field(
        5,
        ge=1,
        description="an idle keep-alive connection is closed after this (the proxy's must be shorter)",
    )
    max_connections: int = Field(
        512,
        ge=8,
        description="open connections at most (also kept below the descriptor limit); past it the "
        "oldest idle one is closed, or the new one refused",
    )
    max_head_bytes: int = Field(
        16_384, ge=1024, description="largest request line + headers (414 for the URL, 431 for headers)"
    )
