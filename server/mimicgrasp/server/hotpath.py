"""The cache-hit fast path, as plain ASGI in front of FastAPI.

A grasp response is a pure function of the request bytes that choose it (method, path,
query, Accept, body) and of the policies loaded at startup, which never change while the
process runs. So once ``/grasp`` has answered 200 to some exact request, the same bytes can
be answered from memory without routing, JSON parsing or validation: this layer keeps a
bounded LRU from a digest of those bytes to the response the app gave (the body object is
the one the app's own cache holds, not a copy). Everything else, and every first request,
goes to the app unchanged, which stays the one place that decides what a request means.

The API key (when set) is checked here too, in constant time, before anything is served.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from starlette.types import ASGIApp, Message, Receive, Scope, Send

_KEPT_HEADERS = (b"content-type", b"etag", b"vary", b"cache-control")


@dataclass(frozen=True)
class Hit:
    headers: list[tuple[bytes, bytes]]
    etag: bytes
    body: bytes


class HotCache:
    def __init__(
        self,
        app: ASGIApp,
        entries: int,
        max_body_bytes: int,
        api_key: str | None,
        on_hit: Callable[[], None],
    ) -> None:
        self.app = app
        self.entries = entries
        self.max_body = max_body_bytes
        self.api_key = api_key.encode() if api_key is not None else None
        self.on_hit = on_hit
        self._hits: OrderedDict[bytes, Hit] = OrderedDict()
        self._lock = threading.Lock()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.entries == 0 or scope["type"] != "http" or scope["path"] != "/grasp":
            await self.app(scope, receive, send)
            return
        method = scope["method"]
        if method not in ("GET", "POST"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        body = b""
        more = method == "POST"
        received: list[Message] = []
        while more:
            message = await receive()
            received.append(message)
            if message["type"] != "http.request":
                break
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body:  # the app answers 413; nothing to index
                await self.app(scope, _replay(received, receive), send)
                return
        if more or not self._authorised(headers):
            await self.app(scope, _replay(received, receive), send)
            return
        key = self._key(method, scope, headers, body)
        with self._lock:
            hit = self._hits.get(key)
            if hit is not None:
                self._hits.move_to_end(key)
        if hit is not None:
            self.on_hit()
            await self._answer(hit, headers.get(b"if-none-match"), send)
            return
        await self.app(scope, _replay(received, receive), self._recording(key, send))

    def _authorised(self, headers: dict[bytes, bytes]) -> bool:
        if self.api_key is None:
            return True
        return hmac.compare_digest(headers.get(b"x-api-key", b""), self.api_key)

    @staticmethod
    def _key(method: str, scope: Scope, headers: dict[bytes, bytes], body: bytes) -> bytes:
        h = hashlib.blake2b(digest_size=20)
        for part in (
            method.encode(),
            scope.get("query_string", b""),
            headers.get(b"accept", b""),
            headers.get(b"content-type", b""),
            body,
        ):
            h.update(len(part).to_bytes(8, "little"))
            h.update(part)
        return h.digest()

    @staticmethod
    async def _answer(hit: Hit, if_none_match: bytes | None, send: Send) -> None:
        if if_none_match in (hit.etag, b"*"):
            keep = [(k, v) for k, v in hit.headers if k != b"content-type"]
            await send({"type": "http.response.start", "status": 304, "headers": keep})
            await send({"type": "http.response.body", "body": b""})
            return
        head = [*hit.headers, (b"content-length", str(len(hit.body)).encode())]
        await send({"type": "http.response.start", "status": 200, "headers": head})
        await send({"type": "http.response.body", "body": hit.body})

    def _recording(self, key: bytes, send: Send) -> Send:
        """Pass the app's answer through; keep it if it is a complete 200."""
        # Headers are copied as the app sent them: outer layers (CORS, request ids) edit the
        # message in place, and add their own to every answer, hits included.
        kept: list[tuple[bytes, bytes]] | None = None
        chunks: list[bytes] = []

        async def wrapped(message: Message) -> None:
            nonlocal kept
            if message["type"] == "http.response.start" and message["status"] == 200:
                kept = [(k.lower(), v) for k, v in message.get("headers", []) if k.lower() in _KEPT_HEADERS]
            elif message["type"] == "http.response.body" and kept is not None:
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    self._store(key, kept, chunks)
            await send(message)

        return wrapped

    def _store(self, key: bytes, headers: list[tuple[bytes, bytes]], chunks: list[bytes]) -> None:
        etag = next((v for k, v in headers if k == b"etag"), None)
        if etag is None:
            return  # not a grasp answer (only those carry an ETag)
        body = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        with self._lock:
            self._hits[key] = Hit(headers, etag, body)
            self._hits.move_to_end(key)
            while len(self._hits) > self.entries:
                self._hits.popitem(last=False)


def _replay(received: list[Message], receive: Receive) -> Receive:
    """A receive that first gives back what was already read."""
    pending = list(received)

    async def replayed() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replayed
