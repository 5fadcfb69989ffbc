"""The service for real: uvicorn on a loopback port, requests over TCP."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from .test_server import policy_dir  # noqa: F401  (the exported test policy)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_uvicorn_serves_a_grasp(policy_dir: Path) -> None:  # noqa: F811
    port = _free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mimicgrasp.server.cli",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--policies",
            str(policy_dir),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        else:
            raise AssertionError("server did not become ready")
        r = httpx.post(f"{base}/grasp", json={"object": {"shape": "cylinder", "scale": 0.8}}, timeout=30)
        assert r.status_code == 200
        assert len(r.json()["frames"]["time"]) == 109
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    # uvicorn drains, then re-raises SIGTERM so the exit status says how it ended.
    assert proc.returncode in (0, -15), out
    assert "Application shutdown complete" in out
    assert "policy broken.onnx refused" in out
