"""The web viewer in a real browser: headless Chromium against uvicorn on loopback."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from .test_server_uvicorn import running_server

ROOT = Path(__file__).resolve().parents[1]


def test_viewer_loads_requests_and_renders_a_grasp(policy_dir: Path, tmp_path: Path) -> None:
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.fail("Debian's chromium is missing: make test installs it (apt-get install chromium)")
    with running_server(policy_dir) as base:
        shot = tmp_path / "viewer.png"
        out = subprocess.run(
            ["node", str(ROOT / "web" / "e2e.mjs"), f"{base}/", str(shot)],
            capture_output=True,
            text=True,
            timeout=180,
            check=False,
        )
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["errors"] == [], result["errors"]
    assert result["status"].startswith("playing 'grasp'"), result
    assert result["metrics"] == 6
    assert result["colours"] > 20, "the canvas looks blank"
    assert shot.stat().st_size > 10_000


def test_the_served_bundle_is_a_fresh_build_of_web_src(tmp_path: Path) -> None:
    """server/.../static/viewer.js is what `make bundle` builds from web/src, byte for byte:
    a change to the source without a rebuild (or an edit of the bundle) fails here."""
    fresh = tmp_path / "viewer.js"
    subprocess.run(
        ["make", "-s", "bundle", f"BUNDLE={fresh}"], cwd=ROOT, check=True, capture_output=True, timeout=300
    )
    served = ROOT / "server" / "mimicgrasp" / "server" / "static" / "viewer.js"
    assert fresh.read_bytes() == served.read_bytes(), "run `make bundle` and commit the bundle"
