"""``mimicgrasp-server``: run the grasp service with uvicorn, one process.

One process per container behind the proxy (docs/DEPLOY.md): a grasp is CPU-bound and
stateless, so replicas scale out, each with one consistent ``/metrics`` and no process of
its own to supervise. More cores in one replica run more rollout threads
(``MAX_CONCURRENCY``)."""

from __future__ import annotations

import argparse
import logging
import socket
from collections.abc import Callable
from pathlib import Path

import uvicorn
from fastapi import FastAPI

from .protocol import Limits, descriptor_budget, protocol_class
from .settings import Settings

# In-flight grasps get this long to finish after SIGTERM; orchestrators must wait longer.
GRACEFUL_SHUTDOWN_S = 20

log = logging.getLogger("mimicgrasp.server")


def configure_logging() -> None:
    """The service's own log lines (policies loaded, SIGTERM drain, connection limits)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def main(argv: list[str] | None = None) -> None:
    base = Settings()
    ap = argparse.ArgumentParser(prog="mimicgrasp-server", description="The MimicGrasp grasp service.")
    ap.add_argument("--host", default=base.host)
    ap.add_argument("--port", type=int, default=base.port)
    ap.add_argument("--policies", type=Path, default=base.policies, help="folder of <name>.onnx policies")
    ap.add_argument(
        "--access-log",
        action=argparse.BooleanOptionalAction,
        default=base.access_log,
        help="log every request (default: off; the proxy in front logs requests)",
    )
    args = ap.parse_args(argv)
    settings = base.model_copy(update={"policies": args.policies})
    configure_logging()
    connections, backlog = descriptor_budget(settings.max_connections)
    if connections < settings.max_connections:
        log.warning(
            "at most %d connections (MAX_CONNECTIONS %d does not fit the descriptor limit)",
            connections,
            settings.max_connections,
        )
    limits = Limits(settings.head_timeout_s, settings.body_timeout_s, connections, settings.max_head_bytes)
    config = uvicorn.Config(
        _app_factory(settings),
        factory=True,
        host=args.host,
        port=args.port,
        http=protocol_class(limits),
        backlog=backlog,
        timeout_keep_alive=settings.keep_alive_s,
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        log_level="info",
        access_log=args.access_log,
    )
    server = uvicorn.Server(config)
    server.run(sockets=[_bound(args.host, args.port)])
    if not server.started:
        raise SystemExit(3)  # the app did not start (uvicorn has logged why)


def _bound(host: str, port: int) -> socket.socket:
    """The listening socket, bound here so that a port in use is a one-line error."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise SystemExit(f"mimicgrasp-server: cannot bind {host}:{port}: {exc.strerror}") from exc
    return sock


def _app_factory(settings: Settings) -> Callable[[], FastAPI]:
    from .app import create_app  # (imports the app only once the command line is read)

    return lambda: create_app(settings)


if __name__ == "__main__":
    main()
