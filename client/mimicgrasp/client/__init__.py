"""MimicGrasp's Python SDK: ``GraspClient`` and ``AsyncGraspClient`` (httpx + pydantic only)."""

from mimicgrasp.wire import ObjectInfo
from mimicgrasp.wire import ObjectRequest as Object

from ._async import AsyncGraspClient
from ._base import GraspResult
from ._sync import GraspClient
from .errors import (
    APIError,
    AuthenticationError,
    BadRequest,
    ConnectionFailed,
    LocalValidationError,
    MeshFileError,
    MimicGraspClientError,
    NotAcceptable,
    NotFound,
    Overloaded,
    RateLimited,
    ServerError,
)

__all__ = [
    "APIError",
    "AsyncGraspClient",
    "AuthenticationError",
    "BadRequest",
    "ConnectionFailed",
    "GraspClient",
    "GraspResult",
    "LocalValidationError",
    "MeshFileError",
    "MimicGraspClientError",
    "NotAcceptable",
    "NotFound",
    "Object",
    "ObjectInfo",
    "Overloaded",
    "RateLimited",
    "ServerError",
]
