"""The service for real: uvicorn on a loopback port, requests over TCP."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

from .test_server import policy_dir  # noqa: F401  (the exported test policy)

_LAST_OUTPUT: list[object] = []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(
    policies: Path, *extra: str, env: dict[str, str] | None = None
) -> tuple[subprocess.Popen[str], str]:
    """Start ``mimicgrasp-server`` on a free loopback port and wait until it is ready
    (``env``: extra MIMICGRASP_* settings)."""
    port = _free_port()
    cmd = [sys.executable, "-m", "mimicgrasp.server.cli", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--policies", str(policies), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, **(env or {})},
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                return proc, base
        except httpx.TransportError:
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("server did not become ready")


@contextlib.contextmanager
def running_server(policies: Path, *extra: str, env: dict[str, str] | None = None) -> Iterator[str]:
    """A ready server until the block ends (then SIGTERM); the exit status and output land
    in ``_LAST_OUTPUT``."""
    proc, base = start_server(policies, *extra, env=env)
    try:
        yield base
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
        _LAST_OUTPUT[:] = [proc.returncode, out]


def test_uvicorn_serves_a_grasp(policy_dir: Path) -> None:  # noqa: F811
    with running_server(policy_dir) as base:
        r = httpx.post(f"{base}/grasp", json={"object": {"shape": "cylinder", "scale": 0.8}}, timeout=30)
        assert r.status_code == 200
        assert len(r.json()["frames"]["time"]) == 109
        assert httpx.get(f"{base}/", timeout=5).headers["content-type"].startswith("text/html")
    code, out = _LAST_OUTPUT
    # uvicorn drains, then re-raises SIGTERM so the exit status says how it ended.
    assert code in (0, -15), out
    assert "Application shutdown complete" in str(out)
    assert "policy broken.onnx refused" in str(out)


def test_sigterm_turns_readiness_off_first_and_finishes_in_flight(policy_dir: Path) -> None:  # noqa: F811
    import concurrent.futures
    import signal as sig

    proc, base = start_server(policy_dir)
    try:
        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            body = {"object": {"shape": "sphere", "scale": 0.7}}
            in_flight = [
                pool.submit(httpx.post, f"{base}/grasp", json={**body, "seed": k}, timeout=60)
                for k in range(4)
            ]
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:  # wait until both rollout slots are busy
                text = httpx.get(f"{base}/metrics", timeout=5).text
                running = next(
                    float(line.split()[1])
                    for line in text.splitlines()
                    if line.startswith("mimicgrasp_rollouts_in_flight ")
                )
                if running >= 2:
                    break
                time.sleep(0.01)
            t0 = time.monotonic()
            proc.send_signal(sig.SIGTERM)
            time.sleep(0.3)
            ready = httpx.get(f"{base}/readyz", timeout=5)
            late = httpx.post(f"{base}/grasp", json={**body, "seed": 99}, timeout=10)
            results = [f.result() for f in in_flight]
        assert ready.status_code == 503  # readiness turned first, the listener still open
        assert late.status_code == 503 and late.headers["retry-after"]
        codes = [r.status_code for r in results]
        assert set(codes) <= {200, 503} and codes.count(200) >= 2  # the running grasps finished
        out, _ = proc.communicate(timeout=30)
        assert time.monotonic() - t0 < 25  # within the grace period (compose: 30 s)
        assert "SIGTERM: not ready" in out and "Application shutdown complete" in out
    finally:
        if proc.poll() is None:
            proc.kill()


def _socket_inodes(port: int, tcp_state: str) -> set[str]:
    """Inodes of the IPv4 sockets on local ``port`` in ``tcp_state`` (/proc/net/tcp: "01"
    ESTABLISHED, "0A" LISTEN)."""
    inodes: set[str] = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        cols = line.split()
        if int(cols[1].split(":")[1], 16) == port and cols[3] == tcp_state:
            inodes.add(cols[9])
    return inodes


def _established_per_process(pids: list[int], port: int) -> dict[int, int]:
    """Per process, its sockets that are ESTABLISHED on local ``port`` (from /proc)."""
    inodes = _socket_inodes(port, "01")
    counts = {}
    for pid in pids:
        links = []
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            with contextlib.suppress(OSError):
                links.append(os.readlink(fd))
        counts[pid] = sum(link.startswith("socket:[") and link[8:-1] in inodes for link in links)
    return counts


def worker_pids(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    kids = [int(x) for x in out.stdout.split()]
    return [k for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


def test_workers_each_listen_and_share_new_connections(policy_dir: Path) -> None:  # noqa: F811
    """--workers 2: a socket each (SO_REUSEPORT), so 16 keep-alive connections opened at
    once land on both workers, not all on whichever accepted first."""
    import signal as sig

    proc, base = start_server(policy_dir, "--workers", "2")
    port = int(base.rsplit(":", 1)[1])
    conns: list[socket.socket] = []
    try:
        workers = listening_workers(proc, port, 2)
        for _ in range(16):
            conns.append(socket.create_connection(("127.0.0.1", port), timeout=10))
        for c in conns:
            c.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
        for c in conns:
            assert c.recv(4096).startswith(b"HTTP/1.1 200")
        counts = _established_per_process(workers, port)
        assert sum(counts.values()) == 16 and min(counts.values()) >= 1, counts
        for c in conns:
            c.close()
        t0 = time.monotonic()
        proc.send_signal(sig.SIGTERM)
        out, _ = proc.communicate(timeout=40)
        # The supervisor forwards SIGTERM: each worker drains and shuts down, then it exits 0.
        assert proc.returncode == 0, out
        assert out.count("SIGTERM: not ready") == 2 and out.count("Application shutdown complete") == 2, out
        assert "all workers stopped" in out and time.monotonic() - t0 < 25
    finally:
        for c in conns:
            c.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)


def listening_workers(proc: subprocess.Popen[str], port: int, n: int) -> list[int]:
    """Wait until ``n`` workers of the supervisor ``proc`` listen on ``port``; their pids."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        workers = [p for p in worker_pids(proc.pid) if _listening(p, port)]
        if len(workers) == n:
            return workers
        time.sleep(0.1)
    raise AssertionError(f"{n} workers are not listening on {port}: {worker_pids(proc.pid)}")


def _listening(pid: int, port: int) -> bool:
    inodes = _socket_inodes(port, "0A")
    with contextlib.suppress(OSError):
        return any(os.readlink(fd)[8:-1] in inodes for fd in Path(f"/proc/{pid}/fd").iterdir())
    return False


def _dies_at_startup(host: str, port: int, options: dict[str, object], ready: object) -> None:
    raise SystemExit(1)  # as uvicorn does when the app factory fails


def _serves_then_dies(host: str, port: int, options: dict[str, object], ready: object) -> None:
    ready.set()  # type: ignore[attr-defined]
    time.sleep(0.3)
    raise SystemExit(1)


def test_a_worker_that_fails_to_start_stops_the_supervisor() -> None:
    """A worker that exits before serving stops everything (exit 3) instead of restarting
    forever; one that dies after serving is replaced."""
    import signal as sig
    import threading
    from multiprocessing.process import BaseProcess
    from multiprocessing.synchronize import Event as EventType

    from mimicgrasp.server.supervisor import Supervisor

    sup = Supervisor("127.0.0.1", 0, 2, 5.0, {}, target=_dies_at_startup)
    t0 = time.monotonic()
    assert sup.run() == 3
    assert time.monotonic() - t0 < 20

    sup = Supervisor("127.0.0.1", 0, 1, 5.0, {}, target=_serves_then_dies)
    started: list[int] = []
    original = sup._start

    def counting_start() -> tuple[BaseProcess, EventType]:
        started.append(1)
        if len(started) == 3:  # the second replacement: enough, stop the supervisor
            threading.Timer(0.1, os.kill, (os.getpid(), sig.SIGTERM)).start()
        return original()

    sup._start = counting_start  # type: ignore[method-assign]  # (counts the starts)
    assert sup.run() == 0
    assert len(started) == 3


def test_a_port_in_use_is_a_clear_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cmd = [sys.executable, "-m", "mimicgrasp.server.cli", "--port", str(port), "--workers", "2"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert f"cannot bind 127.0.0.1:{port}" in proc.stderr, proc.stderr
