"""One error body (RFC 9457 problem+json) and one table from error to status."""

from __future__ import annotations

from typing import Any

import orjson
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from mimicgrasp.core.errors import (
    InvalidInputError,
    MimicGraspError,
    PolicyOutputError,
    SimulationDiverged,
    UnknownMeshError,
)
from mimicgrasp.wire import UNKNOWN_OBJECT_PROBLEM, describe_errors

# The media types the service answers, named once.
PROBLEM = "application/problem+json"
JSON = "application/json"
GLB = "model/gltf-binary"


class ServiceError(Exception):
    """An error the service answers on purpose, with its status and message."""

    def __init__(
        self,
        status: int,
        title: str,
        detail: str,
        headers: dict[str, str] | None = None,
        type: str = "about:blank",
    ) -> None:
        super().__init__(detail)
        self.status, self.title, self.detail, self.headers = status, title, detail, headers or {}
        self.type = type


# Domain error -> (status, title). Order matters: the first matching class wins. Each is a
# pure function of the request (same request and seed, same rollout), so a 500 from this
# table carries ``x-should-retry: false``: a retry would fail the same way.
STATUS_OF: tuple[tuple[type[Exception], int, str], ...] = (
    (UnknownMeshError, 404, "Unknown object"),
    (InvalidInputError, 422, "Invalid input"),
    (SimulationDiverged, 500, "Simulation diverged"),
    (PolicyOutputError, 500, "Policy error"),
    (MimicGraspError, 500, "Simulation error"),
)


# The problem types other than about:blank (RFC 9457 4.2), by error: a client acts on them
# (the SDK uploads a mesh again on UNKNOWN_OBJECT_PROBLEM, docs/API.md "Errors").
TYPE_OF: dict[type[Exception], str] = {UnknownMeshError: UNKNOWN_OBJECT_PROBLEM}


def problem(
    status: int,
    title: str,
    detail: str,
    request: Request | None = None,
    instance: str | None = None,
    **extra: Any,
) -> Response:
    body = {"type": extra.pop("type", "about:blank"), "title": title, "status": status, "detail": detail}
    if request is not None or instance is not None:
        body["instance"] = instance or request.url.path  # type: ignore[union-attr]
    body.update({k: v for k, v in extra.items() if k != "headers"})
    return Response(orjson.dumps(body), status_code=status, media_type=PROBLEM, headers=extra.get("headers"))


async def validation_handler(request: Request, exc: Exception) -> Response:
    if not isinstance(exc, RequestValidationError):
        raise TypeError(f"expected RequestValidationError, got {type(exc).__name__}")
    # A query parameter is named as such (the body's fields are named from its root).
    errs = [{**e, "loc": tuple(e.get("loc", ()))[1:]} if _in_query(e) else e for e in exc.errors()]
    detail, items = describe_errors(errs)
    return problem(422, "Invalid request", detail, request, errors=items)


async def service_handler(request: Request, exc: Exception) -> Response:
    if not isinstance(exc, ServiceError):
        raise TypeError(f"expected ServiceError, got {type(exc).__name__}")
    return problem(exc.status, exc.title, exc.detail, request, headers=exc.headers, type=exc.type)


def _in_query(error: Any) -> bool:
    loc = tuple(error.get("loc", ()))
    return len(loc) > 1 and loc[0] == "query"


async def domain_handler(request: Request, exc: Exception) -> Response:
    for cls, status, title in STATUS_OF:
        if isinstance(exc, cls):
            headers = {"x-should-retry": "false"} if status >= 500 else None
            kind = TYPE_OF.get(cls, "about:blank")
            return problem(status, title, str(exc), request, headers=headers, type=kind)
    return problem(500, "Internal error", "unexpected error", request)


def allowed_methods(request: Request) -> str:
    """Every method some route answers at this path (HEAD wherever GET is): one ``Allow``
    for the path, whichever method was refused."""
    routes = request.app.router.routes
    methods = {
        m
        for m in ("GET", "POST", "PUT", "PATCH", "DELETE")
        if any(r.matches({**request.scope, "method": m})[0] == Match.FULL for r in routes)
    }
    if "GET" in methods:
        methods.add("HEAD")
    return ", ".join(sorted(methods))


async def http_handler(request: Request, exc: Exception) -> Response:
    if not isinstance(exc, StarletteHTTPException):
        raise TypeError(f"expected HTTPException, got {type(exc).__name__}")
    headers = dict(getattr(exc, "headers", None) or {})
    detail = str(exc.detail)
    if exc.status_code == 405:
        headers["Allow"] = allowed_methods(request)
        detail = f"{request.url.path} answers {headers['Allow']}, got {request.method}"
        return problem(405, "Method not allowed", detail, request, headers=headers)
    return problem(exc.status_code, detail, detail, request, headers=headers or None)
