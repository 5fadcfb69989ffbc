"""The connection limits uvicorn lacks, as a subclass of its httptools protocol.

uvicorn closes an idle keep-alive connection (``timeout_keep_alive``) but puts no time
limit on a request being read, and no bound on open connections: a client that sends its
headers a byte at a time, or connects and says nothing, holds a descriptor for ever, and
enough of them lock every new client out. Here (docs/RELIABILITY.md "Connections"):

- the request line and headers must arrive within ``head_timeout_s`` of the connection or
  of the request's first byte, the body within ``body_timeout_s`` of the headers: past it,
  408 (when part of a request came) and the connection is closed;
- the request line and headers are at most ``max_head_bytes`` (414 for the URL, 431 for the
  headers; httptools has no limit of its own);
- at most ``max_connections`` are open, kept below the descriptor limit; one more closes the
  oldest idle one (no request in the app), and if none is idle, the new one gets 503;
- every refusal is problem+json where the server can answer at all, is logged (at most one
  line per kind every ``LOG_EVERY_S``, with the count) and counted in ``/metrics``
  (``mimicgrasp_protocol_refusals_total{reason}``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import resource
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, ClassVar

import orjson
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from .errors import PROBLEM

log = logging.getLogger("mimicgrasp.server")

# Protocol-level refusals by reason, since the process started (one process per container).
REFUSALS: Counter[str] = Counter()
LOG_EVERY_S = 10.0
_last_logged: dict[str, tuple[float, int]] = {}


def refused(reason: str, message: str, *args: object) -> None:
    """Count a refusal and log it, at most once per reason every LOG_EVERY_S."""
    REFUSALS[reason] += 1
    now = time.monotonic()
    last, count = _last_logged.get(reason, (-LOG_EVERY_S, 0))
    if now - last >= LOG_EVERY_S:
        since = f" ({REFUSALS[reason] - count} since the last such line)" if count else ""
        log.warning(message + since, *args)
        _last_logged[reason] = (now, REFUSALS[reason])


@dataclass(frozen=True)
class Limits:
    head_timeout_s: float
    body_timeout_s: float
    max_connections: int
    max_head_bytes: int


def descriptor_budget(wanted: int) -> tuple[int, int]:
    """(connections, listen backlog) that fit under RLIMIT_NOFILE: asyncio accepts up to
    the backlog at once before any connection can be closed, so both must fit beside the
    descriptors already open, with a reserve for the process's own files."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return wanted, 2048
    in_use = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else 16
    free = soft - in_use - 32
    backlog = max(8, min(2048, free // 4))
    return max(1, min(wanted, free - backlog)), backlog


def problem_response(status: int, title: str, detail: str, headers: list[tuple[bytes, bytes]]) -> bytes:
    body = orjson.dumps({"type": "about:blank", "title": title, "status": status, "detail": detail})
    lines = [STATUS_LINE[status]]
    for name, value in headers:
        lines += [name, b": ", value, b"\r\n"]
    lines += [
        b"content-type: " + PROBLEM.encode() + b"\r\n",
        b"content-length: " + str(len(body)).encode() + b"\r\n",
        b"connection: close\r\n\r\n",
        body,
    ]
    return b"".join(lines)


class _Refused(Exception):
    """Raised inside a parser callback to stop parsing; ``send_400_response`` answers."""


# How often the open connections are checked against their deadlines: a limit is kept to
# within this (a timer per request phase cost a heap push and a cancel on every request).
SWEEP_S = 0.25


class GuardedProtocol(HttpToolsProtocol):
    limits: ClassVar[Limits]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._opened = time.monotonic()
        self._deadline = math.inf  # when the request being read must be complete
        self._phase = "head"
        self._head_bytes = 0
        self._refusal: tuple[int, str, str] | None = None

    # -- connections ----------------------------------------------------------------------

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        _start_sweeping(self.loop, self.connections)
        if len(self.connections) > self.limits.max_connections and not self._evict_idle():
            refused("connections", "%d connections open: refused a new one", len(self.connections) - 1)
            self._answer(503, "Too many connections", "the server is at its connection limit; retry later")
            return
        self._expect("head", self.limits.head_timeout_s)

    def _evict_idle(self) -> bool:
        """Close the oldest connection that has no request in the app; False if none has."""
        idle = [
            p
            for p in self.connections
            if isinstance(p, GuardedProtocol)
            and p is not self
            and (p.cycle is None or p.cycle.response_complete)
            and not p.transport.is_closing()
        ]
        if not idle:
            return False
        victim = min(idle, key=lambda p: p._opened)
        refused(
            "evicted",
            "%d connections open (the limit): closed the oldest idle one",
            len(self.connections) - 1,
        )
        victim._close()
        return True

    # -- time limits ----------------------------------------------------------------------

    def _expect(self, phase: str, seconds: float) -> None:
        self._phase, self._deadline = phase, time.monotonic() + seconds

    def _expired(self) -> None:
        self._deadline = math.inf
        if self.transport.is_closing():
            return
        phase = self._phase
        limit = self.limits.head_timeout_s if phase == "head" else self.limits.body_timeout_s
        started = phase == "body" or self._head_bytes > 0
        refused(
            f"{phase}_timeout",
            "closed a connection from %s: the request %s did not arrive within %.1f s",
            self.client,
            "headers" if phase == "head" else "body",
            limit,
        )
        cycle = self.cycle  # (the request being read, or the one before it)
        if started and (cycle is None or cycle.response_complete or not cycle.response_started):
            what = "request line and headers" if phase == "head" else "request body"
            self._answer(408, "Request timeout", f"the {what} did not arrive within {limit:g} s")
        else:
            self._close()  # nothing was asked: no answer owed

    def _answer(self, status: int, title: str, detail: str) -> None:
        # An app still reading this request sees the client gone once the connection closes,
        # and what it sends then is dropped (uvicorn's cycle is disconnected).
        headers = list(self.server_state.default_headers)
        self.transport.write(problem_response(status, title, detail, headers))
        self._close()

    def _close(self) -> None:
        self._deadline = math.inf
        if not self.transport.is_closing():
            self.transport.close()

    # -- parser callbacks -----------------------------------------------------------------

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._head_bytes = 0
        if self._deadline == math.inf:  # a keep-alive request: its own head deadline
            self._expect("head", self.limits.head_timeout_s)

    def on_url(self, url: bytes) -> None:
        self._count(len(url), 414, "URI too long", "the request target")
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count(len(name) + len(value) + 4, 431, "Request header fields too large", "the headers")
        super().on_header(name, value)

    def _count(self, n: int, status: int, title: str, what: str) -> None:
        self._head_bytes += n
        if self._head_bytes > self.limits.max_head_bytes:
            limit = self.limits.max_head_bytes
            self._refusal = (status, title, f"{what} exceeded {limit} bytes (request line and headers)")
            raise _Refused(title)

    def on_headers_complete(self) -> None:
        self._expect("body", self.limits.body_timeout_s)
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        self._deadline = math.inf
        super().on_message_complete()

    def send_400_response(self, msg: str) -> None:
        """Every parse error (bad framing, a limit above) as problem+json."""
        status, title, detail = self._refusal or (400, "Bad request", f"malformed HTTP request ({msg})")
        refused(f"http_{status}", "refused a request from %s: %s", self.client, detail)
        self._answer(status, title, detail)


_sweeping: set[int] = set()


def _start_sweeping(loop: asyncio.AbstractEventLoop, connections: set[Any]) -> None:
    """Once per event loop: every SWEEP_S, expire the connections past their deadline."""
    if id(loop) in _sweeping:
        return
    _sweeping.add(id(loop))

    def sweep() -> None:
        now = time.monotonic()
        for p in [p for p in connections if isinstance(p, GuardedProtocol) and p._deadline <= now]:
            p._expired()
        loop.call_later(SWEEP_S, sweep)

    loop.call_later(SWEEP_S, sweep)


def protocol_class(limits: Limits) -> type[GuardedProtocol]:
    """The protocol uvicorn instantiates per connection (``uvicorn.Config(http=...)``)."""
    return type("MimicGraspProtocol", (GuardedProtocol,), {"limits": limits})
