"""The web viewer as a product page, in headless Chromium over the DevTools protocol against
uvicorn on loopback: the scene on load, playback, camera presets, the reference ghost, hand
side and skeleton, downloads, explained metrics, a sized object in an orientation, a dropped
mesh file, screenshots that are not blank."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings

from .test_server_uvicorn import running_server

ROOT = Path(__file__).resolve().parents[1]
HELDOUT = ROOT / "tests" / "data" / "meshes"


def test_viewer_page_interactions(policy_dir: Path, tmp_path: Path) -> None:
    if shutil.which("chromium") is None:
        pytest.fail("Debian's chromium is missing: make test installs it (make system-deps)")
    with running_server(policy_dir) as base:
        out = subprocess.run(
            ["node", str(ROOT / "web" / "viewer_page.mjs"), f"{base}/", str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=420,
            check=False,
        )
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["errors"] == []
    assert got["onLoad"]["status"].startswith("playing 'grasp'") and got["onLoad"]["colours"] > 20
    assert len(got["onLoad"]["metrics"]) == 6
    assert all(("better" in help or "good" in help) for help, _ in got["onLoad"]["metrics"])
    assert got["downloads"]["glb"] == "glTF" and got["downloads"]["glbName"] == "grasp.glb"
    assert got["downloads"]["jsonFrames"] == got["downloads"]["reference"] > 0
    assert got["pause"] == {"paused": "true", "rate": 0}
    duration = got["scrub"]["duration"]
    assert got["scrub"]["half"] == pytest.approx(duration / 2, abs=0.05)
    fast, slow = got["speed"]["2"], got["speed"]["0.25"]
    assert 1.0 < fast < 3.0 and 0.0 < slow < 0.6 and fast > 3 * slow
    assert got["noLoop"] == pytest.approx(duration)  # without loop it stops at the end
    assert got["views"] == {"distinct": 3, "view": "top"}
    assert got["ghostChanges"]
    left = got["left"]
    assert left["side"] == "left" and left["wrist"] and left["colours"] > 20
    assert left["status"].startswith("playing 'grasp'")
    # The sized form: its inputs only, sent as asked, drawn with its extents (glTF is Y up:
    # the box lying along world y is 12 cm along three's z, 5 cm up), resting on the table.
    sized = got["sized"]
    assert sized["scaleHidden"] and sized["radiusHidden"] and sized["heightShown"]
    half = 0.5**0.5
    assert sized["requested"]["size"] == [0.05, 0.05, 0.12]
    assert sized["requested"]["orientation"] == pytest.approx([half, 0, 0, half], abs=1e-6)
    assert sized["extents"] == pytest.approx([0.05, 0.05, 0.12], abs=1e-3)
    assert sized["firstZ"] == pytest.approx(0.025, abs=1e-3)
    assert sized["capsule"] == pytest.approx([0.04, 0.11, 0.04], abs=1e-3)  # standing: 11 cm up
    assert (
        sized["error"].startswith("422: ") and "object.height" in sized["error"] and "0.5" in sized["error"]
    )
    for name in ("view-front", "view-thumb", "view-top", "ghost-on", "left-cube", "lying-box"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000


def test_the_viewer_uploads_a_dropped_mesh_and_draws_it(policy_dir: Path, tmp_path: Path) -> None:
    """A held-out STL dropped on the view: POST /objects with the size and up asked, then the
    grasp by its id, the object drawn as the uploaded mesh with the asked longest extent."""
    if "post" not in create_app(Settings(policies=policy_dir)).openapi()["paths"].get("/objects", {}):
        pytest.skip("this server has no POST /objects route (issue 18 section 2) yet")
    if shutil.which("chromium") is None:
        pytest.fail("Debian's chromium is missing: make test installs it (make system-deps)")
    manifest = json.loads((HELDOUT / "heldout.json").read_text())
    entry = next(m for m in manifest["meshes"] if m["format"] == "stl")
    mesh = HELDOUT / entry["file"]
    script = [str(ROOT / "web" / "viewer_page.mjs")]
    with running_server(policy_dir, env={"HOME": str(tmp_path), "XDG_CACHE_HOME": str(tmp_path)}) as base:
        args = [f"{base}/", str(tmp_path), str(mesh), str(entry["size_m"]), entry["up"]]
        out = subprocess.run(
            ["node", *script, *args], capture_output=True, text=True, timeout=300, check=False
        )
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["errors"] == []
    drop = got["drop"]
    assert drop["dragging"] and drop["meshId"] and drop["requested"]["mesh"] == drop["meshId"]
    assert drop["meshId"] in drop["info"] and drop["status"].startswith("playing 'grasp'")
    assert max(drop["extents"]) == pytest.approx(entry["size_m"], rel=0.02)
    assert drop["colours"] > 20 and (tmp_path / "dropped-mesh.png").stat().st_size > 10_000


def test_the_served_bundle_is_a_fresh_build_of_web_src(tmp_path: Path) -> None:
    """server/.../static/viewer.js is what `make bundle` builds from web/src, byte for byte:
    a change to the source without a rebuild (or an edit of the bundle) fails here."""
    fresh = tmp_path / "viewer.js"
    subprocess.run(
        ["make", "-s", "bundle", f"BUNDLE={fresh}"], cwd=ROOT, check=True, capture_output=True, timeout=300
    )
    served = ROOT / "server" / "mimicgrasp" / "server" / "static" / "viewer.js"
    assert fresh.read_bytes() == served.read_bytes(), "run `make bundle` and commit the bundle"
