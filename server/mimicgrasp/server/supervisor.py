"""``--workers N`` (N > 1): N uvicorn worker processes, each with its own listening socket on
the same port (SO_REUSEPORT), so that the kernel spreads new connections evenly among them.

uvicorn's own ``--workers`` shares one socket, and whichever worker wakes first accepts every
pending connection: with keep-alive clients one worker ended up holding most of them and
2 workers served 1.38x one (docs/DEPLOY.md). With a socket each, the kernel hashes each new
connection to one listener. Only workers that have finished starting up listen, so no
connection waits on a worker that is still loading its policies.

The supervisor forwards SIGTERM and SIGINT to every worker (each then drains as one worker
does) and waits for them; it replaces a worker that dies, and stops if one fails to start
(the same failure would repeat on every restart). One trade-off: connections still waiting
in a worker's accept queue when it dies are reset (Linux's net.ipv4.tcp_migrate_req = 1
hands them to the other workers instead).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import signal
import socket
import time
from collections.abc import Callable
from multiprocessing.connection import wait
from multiprocessing.process import BaseProcess
from multiprocessing.synchronize import Event as EventType
from types import FrameType
from typing import Any

import uvicorn
from uvicorn.config import STARTUP_FAILURE

log = logging.getLogger("mimicgrasp.supervisor")

_SPAWN = mp.get_context("spawn")


def reuseport_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) with SO_REUSEPORT, not yet listening."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


class _Server(uvicorn.Server):
    """uvicorn's server, which also tells the supervisor once it has started."""

    def __init__(self, config: uvicorn.Config, ready: EventType) -> None:
        super().__init__(config)
        self.ready = ready

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets)
        if self.started:
            self.ready.set()


def worker(host: str, port: int, options: dict[str, Any], ready: EventType) -> None:
    """One worker process: its own socket, the app, and ``ready`` set once it listens."""
    from .cli import configure_logging  # (cli imports this module)

    configure_logging()
    try:
        sock = reuseport_socket(host, port)
    except OSError as exc:
        logging.getLogger("uvicorn.error").error("worker cannot bind %s:%d: %s", host, port, exc)
        raise SystemExit(STARTUP_FAILURE) from exc
    config = uvicorn.Config("mimicgrasp.server.app:create_app", factory=True, **options)
    _Server(config, ready).run(sockets=[sock])


Target = Callable[[str, int, dict[str, Any], EventType], None]


class Supervisor:
    """Runs ``workers`` processes of ``_worker`` until SIGTERM or SIGINT."""

    def __init__(
        self,
        host: str,
        port: int,
        workers: int,
        stop_timeout_s: float,
        options: dict[str, Any],
        target: Target = worker,
    ) -> None:
        self.host, self.workers, self.options, self.target = host, workers, options, target
        self.stop_timeout_s = stop_timeout_s
        # The supervisor's own socket claims the port (and resolves port 0) without listening,
        # so it never receives a connection.
        self._claim = reuseport_socket(host, port)
        self.port: int = self._claim.getsockname()[1]
        self.procs: list[tuple[BaseProcess, EventType]] = []
        self._stop_signal: int | None = None

    def _start(self) -> tuple[BaseProcess, EventType]:
        ready = _SPAWN.Event()
        args = (self.host, self.port, self.options, ready)
        proc = _SPAWN.Process(target=self.target, args=args, name="mimicgrasp-worker")
        proc.start()
        log.info("started worker [%d]", proc.pid)
        return proc, ready

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        del frame
        self._stop_signal = signum

    def run(self) -> int:
        """Serve until a stop signal; the exit status: 0, or STARTUP_FAILURE if a worker failed
        to start."""
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        status = 0
        try:
            log.info(
                "supervisor [%d]: %d workers on %s:%d (SO_REUSEPORT)",
                os.getpid(),
                self.workers,
                self.host,
                self.port,
            )
            self.procs = [self._start() for _ in range(self.workers)]
            while self._stop_signal is None:
                wait([p.sentinel for p, _ in self.procs], timeout=0.5)
                for k, (p, ready) in enumerate(self.procs):
                    if p.is_alive() or self._stop_signal is not None:
                        continue
                    p.join()
                    if not ready.is_set():
                        # It died before serving: the app, its settings or the bind are
                        # broken, and every restart would fail the same way.
                        log.error("worker [%d] failed to start (exit code %s); stopping", p.pid, p.exitcode)
                        self._stop_signal, status = signal.SIGTERM, STARTUP_FAILURE
                        break
                    log.warning("worker [%d] died (exit code %s); replacing it", p.pid, p.exitcode)
                    self.procs[k] = self._start()
        finally:
            self._stop_all(self._stop_signal or signal.SIGTERM)
            for s, handler in previous.items():
                signal.signal(s, handler)
            self._claim.close()
        return status

    def _stop_all(self, signum: int) -> None:
        for p, _ in self.procs:
            if p.is_alive() and p.pid is not None:
                with contextlib.suppress(ProcessLookupError):  # it exited meanwhile
                    os.kill(p.pid, signum)
        deadline = time.monotonic() + self.stop_timeout_s
        for p, _ in self.procs:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                log.error("worker [%d] did not stop in %.0f s; killing it", p.pid, self.stop_timeout_s)
                p.kill()
                p.join()
        log.info("supervisor: all workers stopped")
