"""One exception class per status family, each with status, problem body and request id."""

from __future__ import annotations

from typing import Any


class MimicGraspClientError(Exception):
    """Base of every error this SDK raises."""


class ConnectionFailed(MimicGraspClientError):
    """The server could not be reached (after the retries)."""


class MeshFileError(MimicGraspClientError, ValueError):
    """A mesh the SDK will not send: no such file, a suffix other than .glb, .obj or .stl, or
    an upload parameter out of its domain (raised before any request)."""


class APIError(MimicGraspClientError):
    """The server answered with an error status."""

    def __init__(self, status: int, problem: dict[str, Any], request_id: str | None) -> None:
        self.status = status
        self.problem = problem
        self.request_id = request_id
        detail = problem.get("detail") or problem.get("title") or f"HTTP {status}"
        super().__init__(f"{status}: {detail}" + (f" (request {request_id})" if request_id else ""))


class BadRequest(APIError):
    """400 and 422: the request is invalid (never retried)."""


class AuthenticationError(APIError):
    """401 and 403."""


class NotFound(APIError):
    """404, e.g. an unknown policy, or a mesh id this replica does not hold (problem type
    ``.../unknown-object``: the SDK re-uploads a mesh it sent and retries once on its own)."""


class NotAcceptable(APIError):
    """406, 413, 415: format, size or media type."""


class RateLimited(APIError):
    """429."""


class Overloaded(APIError):
    """503: the server is full; retried, honouring Retry-After."""


class ServerError(APIError):
    """Other 5xx."""


def error_for(status: int, problem: dict[str, Any], request_id: str | None) -> APIError:
    cls: type[APIError]
    if status in (400, 422):
        cls = BadRequest
    elif status in (401, 403):
        cls = AuthenticationError
    elif status == 404:
        cls = NotFound
    elif status in (406, 413, 415):
        cls = NotAcceptable
    elif status == 429:
        cls = RateLimited
    elif status == 503:
        cls = Overloaded
    elif status >= 500:
        cls = ServerError
    else:
        cls = APIError
    return cls(status, problem, request_id)


class LocalValidationError(BadRequest):
    """A mistake caught before any I/O, with the message the server would give."""
