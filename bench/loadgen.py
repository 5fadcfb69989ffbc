"""A small HTTP/1.1 keep-alive load generator on raw asyncio streams, for loopback only.

httpx costs about a millisecond of client CPU a request, which on a 2-core machine caps a
cache-hit measurement near 400 req/s whatever the server does. This client parses only the
status line, the headers it is asked for and Content-Length, and checks every body's length,
so a lost or truncated response is an error, not a faster figure.

Every run is bounded: a fixed list of requests, a per-request timeout.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from urllib.parse import urlsplit


@dataclass(frozen=True)
class Request:
    method: str
    path: str
    body: bytes = b""
    headers: tuple[tuple[str, str], ...] = ()

    def encode(self, host: str, keep_alive: bool = True) -> bytes:
        conn = "keep-alive" if keep_alive else "close"
        lines = [f"{self.method} {self.path} HTTP/1.1", f"Host: {host}", f"Connection: {conn}"]
        lines += [f"{k}: {v}" for k, v in self.headers]
        if self.body or self.method == "POST":
            if not any(k.lower() == "content-type" for k, _ in self.headers):
                lines.append("Content-Type: application/json")
            lines.append(f"Content-Length: {len(self.body)}")
        return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + self.body


@dataclass
class Response:
    status: int
    headers: dict[str, str]
    body: bytes
    seconds: float


@dataclass
class Result:
    responses: list[Response] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def rate(self) -> float:
        return len(self.responses) / self.seconds if self.seconds > 0 else 0.0

    def statuses(self) -> dict[int, int]:
        out: dict[int, int] = {}
        for r in self.responses:
            out[r.status] = out.get(r.status, 0) + 1
        return out


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, dict[str, str], bytes]:
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if ":" in line:
            k, v = line.split(":", 1)
            headers[k.strip().lower()] = v.strip()
    if "content-length" in headers:
        body = await reader.readexactly(int(headers["content-length"]))
    elif headers.get("transfer-encoding", "").lower() == "chunked":
        body = b""
        while True:
            size = int((await reader.readuntil(b"\r\n")).strip(), 16)
            chunk = await reader.readexactly(size + 2)
            if size == 0:
                break
            body += chunk[:-2]
    else:
        body = b""
    return status, headers, body


async def _exchange(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    req: Request,
    host: str,
    keep_alive: bool,
    timeout: float,
) -> Response:
    """One request written and its answer read, timed."""
    t0 = time.perf_counter()
    writer.write(req.encode(host, keep_alive))
    status, headers, body = await asyncio.wait_for(_read_response(reader), timeout)
    return Response(status, headers, body, time.perf_counter() - t0)


async def _connection(
    base: str,
    queue: asyncio.Queue[tuple[int, Request]],
    out: list[Response | None],
    timeout: float,
    errors: list[str],
    keep_alive: bool,
) -> None:
    url = urlsplit(base)
    host, port = url.hostname or "127.0.0.1", url.port or 80
    reader: asyncio.StreamReader | None = None
    writer: asyncio.StreamWriter | None = None
    try:
        while True:
            try:
                i, req = queue.get_nowait()
            except asyncio.QueueEmpty:
                return
            for attempt in range(2):  # a server may close an idle keep-alive connection
                try:
                    if writer is None:
                        reader, writer = await asyncio.open_connection(host, port)
                    if reader is None:
                        raise OSError("no connection")
                    out[i] = res = await _exchange(reader, writer, req, f"{host}:{port}", keep_alive, timeout)
                    if not keep_alive or res.headers.get("connection", "").lower() == "close":
                        writer.close()
                        reader = writer = None
                    break
                except (OSError, asyncio.IncompleteReadError, TimeoutError) as exc:
                    if writer is not None:
                        writer.close()
                    reader = writer = None
                    if attempt == 1:
                        errors.append(f"request {i}: {type(exc).__name__}: {exc}")
    finally:
        if writer is not None:
            writer.close()


async def run(
    base: str, requests: list[Request], concurrency: int, timeout: float = 60.0, keep_alive: bool = True
) -> Result:
    """Send every request once, ``concurrency`` at a time, over keep-alive connections, or
    (``keep_alive=False``) a new connection each: with several server processes sharing one
    listening socket, a few long-lived connections can all land on one process, as no load
    balancer would let them."""
    queue: asyncio.Queue[tuple[int, Request]] = asyncio.Queue()
    for item in enumerate(requests):
        queue.put_nowait(item)
    out: list[Response | None] = [None] * len(requests)
    errors: list[str] = []
    t0 = time.perf_counter()
    await asyncio.gather(
        *(_connection(base, queue, out, timeout, errors, keep_alive) for _ in range(concurrency))
    )
    result = Result([r for r in out if r is not None], errors, time.perf_counter() - t0)
    return result


def post_json(path: str, body: bytes, *headers: tuple[str, str]) -> Request:
    return Request("POST", path, body, tuple(headers))


async def run_balanced(
    bases: list[str], requests: list[Request], concurrency: int, timeout: float = 60.0
) -> Result:
    """Like ``run`` with a new connection per request, but over several servers, each
    request to the one with the fewest in flight (a least-connections balancer, as nginx's
    ``least_conn`` in front of the replicas)."""
    queue: asyncio.Queue[tuple[int, Request]] = asyncio.Queue()
    for item in enumerate(requests):
        queue.put_nowait(item)
    out: list[Response | None] = [None] * len(requests)
    errors: list[str] = []
    in_flight = dict.fromkeys(bases, 0)

    async def client() -> None:
        while True:
            try:
                i, req = queue.get_nowait()
            except asyncio.QueueEmpty:
                return
            base = min(bases, key=lambda b: in_flight[b])
            url = urlsplit(base)
            host, port = url.hostname or "127.0.0.1", url.port or 80
            in_flight[base] += 1
            writer: asyncio.StreamWriter | None = None
            try:
                reader, writer = await asyncio.open_connection(host, port)
                out[i] = await _exchange(reader, writer, req, f"{host}:{port}", False, timeout)
            except (OSError, asyncio.IncompleteReadError, TimeoutError) as exc:
                errors.append(f"request {i} to {base}: {type(exc).__name__}: {exc}")
            finally:
                in_flight[base] -= 1
                if writer is not None:
                    writer.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(client() for _ in range(concurrency)))
    return Result([r for r in out if r is not None], errors, time.perf_counter() - t0)
