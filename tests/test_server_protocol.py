"""The defects that live at the protocol layer, reproduced against the real server (uvicorn
on loopback) over raw sockets: slow and silent clients, idle connections under a descriptor
limit, a client leaving mid-body, repeated headers, HEAD, a Host-built redirect and
protocol errors (docs/RELIABILITY.md "Connections" and "Headers"). Every wait is bounded."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import httpx
import orjson

from .test_server_uvicorn import _LAST_OUTPUT, running_server

BODY = orjson.dumps({"object": {"shape": "sphere", "scale": 0.65}, "seed": 4})
FAST = {"MIMICGRASP_HEAD_TIMEOUT_S": "1", "MIMICGRASP_BODY_TIMEOUT_S": "1", "MIMICGRASP_KEEP_ALIVE_S": "1"}


def _connect(base: str) -> socket.socket:
    host, port = base.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def _read_all(sock: socket.socket, limit_s: float = 10.0) -> tuple[bytes, float]:
    """Everything until the server closes the connection, and how long that took."""
    t0 = time.monotonic()
    sock.settimeout(limit_s)
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    return data, time.monotonic() - t0


def _status(raw: bytes) -> int:
    return int(raw.split(b" ", 2)[1])


def _header(raw: bytes, name: bytes) -> bytes | None:
    head = raw.split(b"\r\n\r\n", 1)[0]
    for line in head.split(b"\r\n")[1:]:
        k, _, v = line.partition(b":")
        if k.strip().lower() == name:
            return v.strip()
    return None


def _problem(raw: bytes) -> dict[str, object]:
    assert _header(raw, b"content-type") == b"application/problem+json", raw[:400]
    body: dict[str, object] = orjson.loads(raw.split(b"\r\n\r\n", 1)[1])
    return body


def _post(body: bytes, *headers: str) -> bytes:
    lines = ["POST /grasp HTTP/1.1", "Host: t", f"Content-Length: {len(body)}", *headers]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


# -- headers --------------------------------------------------------------------------------


def test_repeated_headers_cannot_poison_the_cache(policy_dir: Path) -> None:
    """Two Accept lines are one list (RFC 9110 5.3), read the same way for the key and the
    answer: the GLB they ask for never lands under the key a default client uses. A second
    Content-Type or X-API-Key is refused, so no layer can read one and answer the other."""
    with running_server(policy_dir) as base:
        with _connect(base) as s:
            ctype = "Content-Type: application/json"
            s.sendall(_post(BODY, ctype, "Accept: model/gltf-binary", "Accept: */*", "Connection: close"))
            raw, _ = _read_all(s)
        assert _status(raw) == 200 and _header(raw, b"content-type") == b"model/gltf-binary"
        for client in range(2):  # then a default client, twice (the second is a cache hit)
            r = httpx.post(f"{base}/grasp", content=BODY, headers={"Content-Type": "application/json"})
            assert r.status_code == 200 and r.headers["content-type"] == "application/json", client
            assert r.content[:1] == b"{"
        for twice in ("Content-Type: text/plain", "X-API-Key: a\r\nX-API-Key: b"):
            with _connect(base) as s:
                s.sendall(_post(BODY, "Content-Type: application/json", twice, "Connection: close"))
                raw, _ = _read_all(s)
            assert _status(raw) == 400 and "once" in str(_problem(raw)["detail"]), raw[:300]


# -- time limits and connection bounds ------------------------------------------------------


def test_slow_silent_and_idle_connections_are_closed_and_logged(policy_dir: Path) -> None:
    with running_server(policy_dir, env=FAST) as base:
        with _connect(base) as silent:  # connects, says nothing: closed, nothing owed
            raw, took = _read_all(silent)
        assert raw == b"" and 0.8 < took < 3, took
        with _connect(base) as slow:  # a header a byte at a time: 408 at the head deadline
            slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n")
            t0 = time.monotonic()
            slow.settimeout(0.25)
            raw = b""
            while time.monotonic() - t0 < 5:
                try:
                    slow.sendall(b"X")
                    chunk = slow.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not chunk:
                    break
                raw += chunk
            took = time.monotonic() - t0
        assert _status(raw) == 408 and _problem(raw)["status"] == 408 and took < 3, (raw[:200], took)
        with _connect(base) as partial:  # a body that stops halfway: 408 at the body deadline
            partial.sendall(_post(b"x" * 100, "Content-Type: application/json")[:-90])
            raw, took = _read_all(partial)
        assert _status(raw) == 408 and "body" in str(_problem(raw)["detail"]) and took < 3, raw[:300]
        with _connect(base) as idle:  # a keep-alive connection, idle after its answer
            idle.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
            raw, took = _read_all(idle)
        assert _status(raw) == 200 and 0.8 < took < 3, took
        metrics = httpx.get(f"{base}/metrics").text
    out = str(_LAST_OUTPUT[1])
    assert "the request headers did not arrive within 1.0 s" in out
    assert "the request body did not arrive within 1.0 s" in out
    assert 'mimicgrasp_protocol_refusals_total{reason="head_timeout"}' in metrics


def test_idle_connections_cannot_lock_out_new_clients(policy_dir: Path) -> None:
    """140 silent connections under a 128-descriptor limit (and a head timeout longer than
    the test): the connection bound closes the oldest idle ones, a new client is served."""
    env = {"MIMICGRASP_HEAD_TIMEOUT_S": "120"}
    idle: list[socket.socket] = []
    try:
        with running_server(policy_dir, env=env, max_files=128) as base:
            for _ in range(140):
                idle.append(_connect(base))
            time.sleep(0.5)
            t0 = time.monotonic()
            r = httpx.get(f"{base}/healthz", timeout=5)
            took = time.monotonic() - t0
            assert r.status_code == 200 and took < 2, took
            assert httpx.post(
                f"{base}/grasp", content=BODY, headers={"Content-Type": "application/json"}
            ).is_success
    finally:
        for s in idle:
            s.close()
    out = str(_LAST_OUTPUT[1])
    assert "closed the oldest idle one" in out and "at most" in out, out[-3000:]


def test_a_client_leaving_mid_body_is_counted_without_a_traceback(policy_dir: Path) -> None:
    with running_server(policy_dir) as base:
        for _ in range(3):
            with _connect(base) as s:
                s.sendall(b"POST /grasp HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n")
                s.sendall(b"Content-Length: 200\r\n\r\n" + BODY[:20])
                time.sleep(0.1)
        time.sleep(0.5)
        metrics = httpx.get(f"{base}/metrics").text
    out = str(_LAST_OUTPUT[1])
    assert "Traceback" not in out and "Exception in ASGI application" not in out, out[-3000:]
    assert 'mimicgrasp_requests_total{route="/grasp",status="499"} 3.0' in metrics, metrics


# -- methods, redirects, protocol errors ----------------------------------------------------


def test_head_answers_every_get_route_and_allow_is_one_list(policy_dir: Path) -> None:
    with running_server(policy_dir) as base, httpx.Client(base_url=base, timeout=30) as c:
        for path in (
            "/healthz",
            "/readyz",
            "/policies",
            "/metrics",
            "/",
            "/docs",
            "/grasp?shape=cube&scale=0.5",
        ):
            get, head = c.get(path), c.head(path)
            assert head.status_code == get.status_code == 200, path
            assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"], path
            if path != "/metrics":  # (its counters move between the two)
                assert head.headers["content-length"] == get.headers["content-length"], path
        allows = {
            m: c.request(m, "/grasp").headers.get("allow") for m in ("PUT", "PATCH", "DELETE", "OPTIONS")
        }
        assert set(allows.values()) == {"GET, HEAD, POST"}, allows
        r = c.post("/healthz")
        assert r.status_code == 405 and r.headers["allow"] == "GET, HEAD", r.headers
        assert r.headers["content-type"] == "application/problem+json"


def test_no_redirect_is_built_from_the_host_header(policy_dir: Path) -> None:
    with running_server(policy_dir) as base:
        for path in ("/grasp/", "/healthz/", "/grasp/?shape=cube&scale=0.5"):
            r = httpx.get(f"{base}{path}", headers={"Host": "evil.example"})
            assert r.status_code == 404 and "location" not in r.headers, (path, r.headers)
            assert r.headers["content-type"] == "application/problem+json"


BAD = [
    (b"GET /grasp?" + b"a" * 20_000 + b" HTTP/1.1\r\nHost: t\r\n\r\n", 414),
    (b"GET /healthz HTTP/1.1\r\nHost: t\r\nX-Big: " + b"b" * 20_000 + b"\r\n\r\n", 431),
    (b"POST /grasp HTTP/1.1\r\nHost: t\r\nContent-Length: abc\r\n\r\n", 400),
    (b"POST /grasp HTTP/1.1\r\nHost: t\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n", 400),
    (b"HELLO THERE\r\n\r\n", 400),
]


def test_protocol_errors_are_problem_json(policy_dir: Path) -> None:
    """A URL or headers over the limit, bad framing, not HTTP: a problem+json answer (the
    connection then closes), counted in /metrics."""
    with running_server(policy_dir) as base:
        for request_bytes, status in BAD:
            with _connect(base) as s:
                s.sendall(request_bytes)
                raw, _ = _read_all(s)
            assert _status(raw) == status, (request_bytes[:60], raw[:300])
            assert _problem(raw)["status"] == status
        metrics = httpx.get(f"{base}/metrics").text
    for reason, n in (("http_414", 1), ("http_431", 1), ("http_400", 3)):
        assert f'mimicgrasp_protocol_refusals_total{{reason="{reason}"}} {n}.0' in metrics, metrics
