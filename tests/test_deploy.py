"""Deployment: the Dockerfile, compose file and Kubernetes manifests are linted and checked,
the proxy configuration runs for real (Debian's nginx over two local servers), and the
image's install steps run in a fresh virtual environment."""

from __future__ import annotations

import contextlib
import re
import shutil
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import yaml

from mimicgrasp.server.cli import GRACEFUL_SHUTDOWN_S

from .test_server_uvicorn import running_server

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _final_stage() -> str:
    text = (ROOT / "Dockerfile").read_text()
    return text[text.rindex("\nFROM ") :]


def test_hadolint_is_clean() -> None:
    out = subprocess.run(
        [str(BIN / "hadolint"), str(ROOT / "Dockerfile")], capture_output=True, text=True, check=False
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_dockerfile_final_stage() -> None:
    final = _final_stage()
    user = re.search(r"^USER (\d+):(\d+)$", final, re.M)
    assert user and int(user.group(1)) > 0 and int(user.group(2)) > 0  # numeric, not root
    assert re.search(r'^CMD \[".+"\]$', final, re.M)  # exec form
    assert "HEALTHCHECK" in final and "/readyz" in final
    assert "MIMICGRASP_WORKERS" not in final  # one process per container: no workers setting
    text = (ROOT / "Dockerfile").read_text()
    assert "[trainer" not in text and "torch" not in "".join(re.findall(r"^RUN .*$", text, re.M))
    assert "pip install" not in final  # installs happen in the build stage only


def test_dclint_is_clean_and_compose_is_production_shaped() -> None:
    out = subprocess.run(
        [str(ROOT / "web" / "node_modules" / ".bin" / "dclint"), str(ROOT / "docker-compose.yml")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0 and "problem" not in out.stdout, out.stdout + out.stderr
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    grasp, proxy = doc["services"]["grasp"], doc["services"]["proxy"]
    assert "ports" not in grasp and grasp["deploy"]["replicas"] >= 2
    assert grasp["read_only"] and proxy["read_only"]
    assert grasp["deploy"]["resources"]["limits"]["cpus"] and grasp["deploy"]["resources"]["limits"]["memory"]
    assert "/readyz" in " ".join(grasp["healthcheck"]["test"])
    assert int(grasp["stop_grace_period"].rstrip("s")) > GRACEFUL_SHUTDOWN_S
    assert grasp["restart"] == "unless-stopped"


def test_kubernetes_manifests_validate() -> None:
    files = sorted((ROOT / "deploy" / "k8s").glob("*.yaml"))
    out = subprocess.run(
        [str(BIN / "kubernetes-validate"), "--strict", "-k", "1.30.0", *map(str, files)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    kinds = {yaml.safe_load(f.read_text())["kind"] for f in files}
    assert kinds == {"Deployment", "Service", "HorizontalPodAutoscaler"}
    dep = yaml.safe_load((ROOT / "deploy" / "k8s" / "deployment.yaml").read_text())
    spec = dep["spec"]["template"]["spec"]
    (c,) = spec["containers"]
    assert (
        c["readinessProbe"]["httpGet"]["path"] == "/readyz"
        and c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    )
    assert c["resources"]["requests"]["cpu"] and spec["terminationGracePeriodSeconds"] > GRACEFUL_SHUTDOWN_S


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _nginx(tmp_path: Path, upstreams: list[str]) -> Iterator[str]:
    """Debian's nginx with the production proxy.conf in front of ``upstreams``."""
    nginx = shutil.which("nginx") or "/usr/sbin/nginx"
    if not Path(nginx).exists():
        pytest.fail("Debian's nginx is missing: make test installs it (apt-get install nginx)")
    port = _port()
    servers = "".join(f"server {u.removeprefix('http://')} max_fails=1 fail_timeout=30s; " for u in upstreams)
    conf = tmp_path / "nginx.conf"
    conf.write_text(f"""
daemon off; worker_processes 1; pid {tmp_path}/nginx.pid; error_log {tmp_path}/error.log warn;
events {{ worker_connections 64; }}
http {{
    access_log off;
    client_body_temp_path {tmp_path}/body; proxy_temp_path {tmp_path}/proxy;
    fastcgi_temp_path {tmp_path}/fcgi; uwsgi_temp_path {tmp_path}/uwsgi; scgi_temp_path {tmp_path}/scgi;
    upstream grasp {{ {servers} }}
    server {{ listen 127.0.0.1:{port}; include {ROOT}/deploy/nginx/proxy.conf; }}
}}""")
    proc = subprocess.Popen([nginx, "-c", str(conf), "-p", str(tmp_path)], stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            try:
                httpx.get(f"{url}/healthz", timeout=1)
                break
            except httpx.TransportError:
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_nginx_spreads_skips_a_stopped_replica_and_reflects_the_pool(
    policy_dir: Path,
    tmp_path: Path,
) -> None:
    with running_server(policy_dir) as a:
        a_addr = a.removeprefix("http://")
        with running_server(policy_dir) as b:
            b_addr = b.removeprefix("http://")
            with _nginx(tmp_path, [a, b]) as proxy:
                seen = Counter(
                    httpx.get(f"{proxy}/readyz", timeout=5).headers["x-upstream"] for _ in range(20)
                )
                assert set(seen) == {a_addr, b_addr} and min(seen.values()) >= 5  # spread over both
                r = httpx.post(
                    f"{proxy}/grasp", json={"object": {"shape": "sphere", "scale": 0.6}}, timeout=60
                )
                assert r.status_code == 200 and r.headers["x-request-id"]
        # b has stopped; nginx (a fresh one over the same pool) skips it for every request.
        with _nginx(tmp_path, [a, b]) as proxy:
            answers = [httpx.get(f"{proxy}/readyz", timeout=5) for _ in range(10)]
            assert all(r.status_code == 200 for r in answers)
            assert {r.headers["x-upstream"].split(",")[-1].strip() for r in answers} == {a_addr}
    # Both replicas are down: the pool is not ready, and the proxy says so.
    with _nginx(tmp_path, [a, b]) as proxy:
        assert httpx.get(f"{proxy}/readyz", timeout=10).status_code == 502


def test_image_install_steps_in_a_fresh_venv(tmp_path: Path) -> None:
    """The build stage's RUN line, with /opt/venv replaced by a fresh venv here."""
    text = (ROOT / "Dockerfile").read_text()
    run = re.search(r"^RUN (python -m venv /opt/venv.*?)(?:\n\n|\nFROM)", text, re.M | re.S)
    assert run is not None
    command = run.group(1).replace("\\\n", " ").replace("/opt/venv", str(tmp_path / "venv"))
    subprocess.run(["bash", "-c", command], cwd=ROOT, check=True, capture_output=True, timeout=900)
    py = tmp_path / "venv" / "bin" / "python"
    probe = "import importlib.util as u, mimicgrasp.server.app; print(u.find_spec('torch') is None)"
    out = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"  # the server's image has no torch
    assert (tmp_path / "venv" / "bin" / "mimicgrasp-server").exists()
    # '.[server]' alone carries the wire contract, and none of the SDK.
    probe = "import importlib.util as u, mimicgrasp.wire; print(u.find_spec('mimicgrasp.client') is None)"
    out = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout.strip() == "True"
    # The compiled step is built and used there (from site-packages, not this tree).
    probe = "from mimicgrasp.core import env, _step; print(env.kernel_available(), _step.__file__)"
    out = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, check=True, cwd=tmp_path)
    available, where = out.stdout.split()
    assert available == "True" and where.startswith(str(tmp_path / "venv")), out.stdout
    # Every file that install reads is copied into the build stage.
    copied = " ".join(re.findall(r"^COPY (?!--from)(.*)$", text, re.M))
    for needed in (
        "pyproject.toml",
        "setup.py",
        "README.md",
        "client/mimicgrasp/wire",
        "core",
        "server",
        "trainer",
    ):
        assert needed in copied.split(), needed
