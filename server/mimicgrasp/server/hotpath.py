"""The front of the app, as plain ASGI in front of FastAPI: what every request passes before
routing, and the cache-hit fast path.

For every request: a repeated single-valued header (``headers.SINGLE``) is a 400, and HEAD
is answered as GET without the body. For ``POST /grasp``, the body's framing: its coding
and media type (415) and its size (413, read with the bound, never past it).

Then a hit: a ``/grasp`` request is read the way the routes read it (the same header
functions, the same models, the same canonical key, the same API-key check) and if the one
response cache (``cache.py``) holds its key, answered from it without routing. Anything
else, a miss or anything the routes would refuse, goes to the app unchanged, which stays
the one place that answers errors."""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING
from urllib.parse import parse_qsl

import orjson
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from mimicgrasp.wire import GraspRequest

from .cache import cache_key, etag_of, grasp_headers, mime_of
from .errors import ServiceError, problem
from .forms import parse_query
from .headers import check_body_coding, choose, collect, etag_matches, key_ok

if TYPE_CHECKING:
    from .state import State


class _ClientGone(Exception):
    """The client left before its body arrived."""


class Front:
    def __init__(self, app: ASGIApp, state: State) -> None:
        self.app, self.state = app, state

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        try:
            fields = collect(scope["headers"])
            if scope["method"] == "HEAD":  # routed as GET; uvicorn and _headers_only drop the body
                scope, send = {**scope, "method": "GET"}, _headers_only(send)
            if scope["path"] != "/grasp" or scope["method"] not in ("GET", "POST"):
                await self.app(scope, receive, send)
                return
            body = b""
            if scope["method"] == "POST":
                check_body_coding(fields.get(b"content-type"), fields.get(b"content-encoding"))
                body = await self._body(fields, receive)
        except ServiceError as exc:
            response = problem(exc.status, exc.title, exc.detail, instance=scope["path"], headers=exc.headers)
            await response(scope, receive, send)
            return
        except _ClientGone:
            return  # nobody to answer; ObserveMiddleware counts it (499)
        if await self._hit(scope, fields, body, send):
            return
        await self.app(scope, _replay(body, receive), send)

    async def _body(self, fields: dict[bytes, str], receive: Receive) -> bytes:
        limit = self.state.settings.max_body_bytes
        declared = fields.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            raise ServiceError(
                413, "Body too large", f"request body must be at most {limit} bytes, got {declared}"
            )
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                raise _ClientGone
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                raise ServiceError(413, "Body too large", f"request body must be at most {limit} bytes")
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    async def _hit(self, scope: Scope, fields: dict[bytes, str], body: bytes, send: Send) -> bool:
        state = self.state
        if state.registry is None or state.cache.max_bytes == 0:
            return False
        if not key_ok(state.settings.api_key, fields.get(b"x-api-key")):
            return False
        accept = fields.get(b"accept")
        # The request's bytes name its canonical key: once a spelling has hit, the cache
        # keeps that alias (an entry like any other, in the same byte bound) and the next
        # repeat skips validation and canonicalisation.
        alias = _alias(scope["method"], scope["query_string"], accept, body)
        known = state.cache.get(alias)
        key = known.decode() if known is not None else self._key(scope, body, accept)
        if key is None:
            return False
        hit = state.cache.get(key)
        if hit is None:
            return False
        if known is None:
            state.cache.put(alias, key.encode())
        state.metrics.cache_hits.inc()
        if etag_matches(fields.get(b"if-none-match"), etag_of(key)):
            await send({"type": "http.response.start", "status": 304, "headers": grasp_headers(key, None)})
            await send({"type": "http.response.body", "body": b""})
            return True
        head = [*grasp_headers(key, mime_of(key)), (b"content-length", str(len(hit)).encode())]
        await send({"type": "http.response.start", "status": 200, "headers": head})
        await send({"type": "http.response.body", "body": hit})
        return True

    def _key(self, scope: Scope, body: bytes, accept: str | None) -> str | None:
        """The canonical key, read as the routes read it; None for anything they refuse."""
        registry = self.state.registry
        try:
            if scope["method"] == "POST":
                req = GraspRequest.model_validate(orjson.loads(body))
                fmt = _format_only(scope["query_string"])
            else:
                req, fmt = parse_query(scope["query_string"])
            mime = choose(fmt, accept)
        except Exception:  # anything the app refuses, the app answers
            return None
        loaded = registry.policies.get(req.policy) if registry is not None else None
        return None if loaded is None else cache_key(req, loaded.policy.info.sha256, mime)


def _alias(method: str, query: bytes, accept: str | None, body: bytes) -> str:
    # NUL separates the parts: no method, query or header value holds one, the body is last.
    raw = b"\0".join((method.encode(), query, (accept or "").encode("latin-1"), body))
    return "raw:" + hashlib.blake2b(raw, digest_size=20).hexdigest()


def _format_only(query_string: bytes) -> str | None:
    """POST reads only ``format=`` from its query (once: repeated is the route's 422)."""
    found = [v for k, v in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True) if k == "format"]
    if len(found) > 1:
        raise ValueError("format given more than once")
    return found[0] if found else None


def _headers_only(send: Send) -> Send:
    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.body":
            message = {**message, "body": b""}
        await send(message)

    return wrapped


def _replay(body: bytes, receive: Receive) -> Receive:
    """The body already read, then whatever the connection says next (a disconnect)."""
    sent = False

    async def replayed() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replayed
