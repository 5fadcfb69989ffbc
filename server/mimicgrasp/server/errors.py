"""One error body (RFC 9457 problem+json) and one table from error to status."""

from __future__ import annotations

from typing import Any

import orjson
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from mimicgrasp.core.errors import InvalidInputError, MimicGraspError, PolicyOutputError, SimulationDiverged
from mimicgrasp.wire import describe_errors

# The media types the service answers, named once.
PROBLEM = "application/problem+json"
JSON = "application/json"
GLB = "model/gltf-binary"


class ServiceError(Exception):
    """An error the service answers on purpose, with its status and message."""

    def __init__(self, status: int, title: str, detail: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status, self.title, self.detail, self.headers = status, title, detail, headers or {}


# Domain error -> (status, title). Order matters: the first matching class wins.
STATUS_OF: tuple[tuple[type[Exception], int, str], ...] = (
    (InvalidInputError, 422, "Invalid input"),
    (SimulationDiverged, 500, "Simulation diverged"),
    (PolicyOutputError, 500, "Policy error"),
    (MimicGraspError, 500, "Simulation error"),
)


def problem(status: int, title: str, detail: str, request: Request | None = None, **extra: Any) -> Response:
    body = {"type": "about:blank", "title": title, "status": status, "detail": detail}
    if request is not None:
        body["instance"] = request.url.path
    body.update({k: v for k, v in extra.items() if k != "headers"})
    return Response(orjson.dumps(body), status_code=status, media_type=PROBLEM, headers=extra.get("headers"))


async def validation_handler(request: Request, exc: Exception) -> Response:
    if not isinstance(exc, RequestValidationError):
        raise TypeError(f"expected RequestValidationError, got {type(exc).__name__}")
    detail, items = describe_errors(list(exc.errors()))
    return problem(422, "Invalid request", detail, request, errors=items)


async def service_handler(request: Request, exc: Exception) -> Response:
    if not isinstance(exc, ServiceError):
        raise TypeError(f"expected ServiceError, got {type(exc).__name__}")
    return problem(exc.status, exc.title, exc.detail, request, headers=exc.headers)


async def domain_handler(request: Request, exc: Exception) -> Response:
    for cls, status, title in STATUS_OF:
        if isinstance(exc, cls):
            return problem(status, title, str(exc), request)
    return problem(500, "Internal error", "unexpected error", request)


async def http_handler(request: Request, exc: Exception) -> Response:
    if not isinstance(exc, StarletteHTTPException):
        raise TypeError(f"expected HTTPException, got {type(exc).__name__}")
    return problem(
        exc.status_code, str(exc.detail), str(exc.detail), request, headers=getattr(exc, "headers", None)
    )
