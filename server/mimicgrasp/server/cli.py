"""``mimicgrasp-server``: run the grasp service with uvicorn."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import uvicorn

from .settings import Settings
from .supervisor import Supervisor

# In-flight grasps get this long to finish after SIGTERM; orchestrators must wait longer.
GRACEFUL_SHUTDOWN_S = 20
# The supervisor waits this long for its workers (drain, then the graceful shutdown).
STOP_TIMEOUT_S = GRACEFUL_SHUTDOWN_S + 10


def configure_logging() -> None:
    """The service's own log lines (policies loaded, SIGTERM drain), in every process."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def main(argv: list[str] | None = None) -> None:
    base = Settings()
    ap = argparse.ArgumentParser(prog="mimicgrasp-server", description="The MimicGrasp grasp service.")
    ap.add_argument("--host", default=base.host)
    ap.add_argument("--port", type=int, default=base.port)
    ap.add_argument("--workers", type=int, default=base.workers)
    ap.add_argument("--policies", type=Path, default=base.policies, help="folder of <name>.onnx policies")
    ap.add_argument(
        "--access-log",
        action=argparse.BooleanOptionalAction,
        default=base.access_log,
        help="log every request (default: off; the proxy in front logs requests)",
    )
    args = ap.parse_args(argv)
    # Workers are separate processes that build their app from the environment.
    os.environ["MIMICGRASP_POLICIES"] = str(args.policies)
    os.environ["MIMICGRASP_WORKERS"] = str(args.workers)  # each worker's share of the cores
    configure_logging()
    options = {
        "timeout_graceful_shutdown": GRACEFUL_SHUTDOWN_S,
        "log_level": "info",
        "access_log": args.access_log,
    }
    if args.workers == 1:
        uvicorn.run(
            "mimicgrasp.server.app:create_app", factory=True, host=args.host, port=args.port, **options
        )
        return
    # Several workers: a socket each (SO_REUSEPORT), not uvicorn's one shared socket.
    try:
        sup = Supervisor(args.host, args.port, args.workers, STOP_TIMEOUT_S, options)
    except OSError as exc:
        raise SystemExit(f"mimicgrasp-server: cannot bind {args.host}:{args.port}: {exc}") from exc
    raise SystemExit(sup.run())


if __name__ == "__main__":
    main()
