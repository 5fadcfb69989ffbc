"""The service for real: uvicorn on a loopback port, requests over TCP."""

from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def running_server(policies: Path, *extra: str) -> Iterator[str]:
    """``mimicgrasp-server`` on a free loopback port until the block ends (then SIGTERM);
    the exit status and output land in ``_LAST_OUTPUT``."""
    port = _free_port()
    cmd = [sys.executable, "-m", "mimicgrasp.server.cli", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--policies", str(policies), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        else:
            raise AssertionError("server did not become ready")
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
