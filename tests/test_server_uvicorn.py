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

_LAST_OUTPUT: list[object] = []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(
    policies: Path, *extra: str, env: dict[str, str] | None = None, max_files: int | None = None
) -> tuple[subprocess.Popen[str], str]:
    """Start ``mimicgrasp-server`` on a free loopback port and wait until it is ready
    (``env``: extra MIMICGRASP_* settings; ``max_files``: its RLIMIT_NOFILE)."""
    port = _free_port()
    cmd = [sys.executable, "-m", "mimicgrasp.server.cli", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--policies", str(policies), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, **(env or {})},
        preexec_fn=None if max_files is None else lambda: _limit_files(max_files),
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


def _limit_files(n: int) -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))


@contextlib.contextmanager
def running_server(
    policies: Path, *extra: str, env: dict[str, str] | None = None, max_files: int | None = None
) -> Iterator[str]:
    """A ready server until the block ends (then SIGTERM); the exit status and output land
    in ``_LAST_OUTPUT``."""
    proc, base = start_server(policies, *extra, env=env, max_files=max_files)
    try:
        yield base
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
        _LAST_OUTPUT[:] = [proc.returncode, out]


def test_uvicorn_serves_a_grasp(policy_dir: Path) -> None:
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


def test_sigterm_turns_readiness_off_first_and_finishes_in_flight(policy_dir: Path) -> None:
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


def test_a_port_in_use_is_a_clear_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cmd = [sys.executable, "-m", "mimicgrasp.server.cli", "--port", str(port)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert f"cannot bind 127.0.0.1:{port}" in proc.stderr, proc.stderr


def test_docs_and_redoc_render_in_a_browser_without_a_network(policy_dir: Path) -> None:
    """Headless Chromium (on a machine that reaches no CDN) renders Swagger UI's operations
    and ReDoc's from the package's own bundles."""
    import shutil

    chromium = shutil.which("chromium")
    if chromium is None:
        raise AssertionError("Debian's chromium is missing (apt-get install chromium)")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=8000", "--dump-dom"]
    with running_server(policy_dir) as base:
        dom = {
            page: subprocess.run(
                [chromium, *flags, f"{base}{page}"], capture_output=True, text=True, timeout=120, check=False
            ).stdout
            for page in ("/docs", "/redoc")
        }
    assert 'data-path="/grasp"' in dom["/docs"] and 'data-path="/readyz"' in dom["/docs"], dom["/docs"][
        -2000:
    ]
    assert "Learned, physics-checked hand grasps" in dom["/redoc"] and "/grasp" in dom["/redoc"], dom[
        "/redoc"
    ][-2000:]
