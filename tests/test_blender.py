"""Blender's own glTF importer on our GLB: the armature, the skinning and the action.

Blender runs as the ``bpy`` module (the wheel for this Python) in its own environment,
``.venv-blender`` (bpy pins numpy < 2, the project needs numpy 2): the interpreter is
``$MIMICGRASP_BLENDER_PYTHON`` or ``.venv-blender/bin/python``."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from mimicgrasp.core.gltf import bone_names

from . import glbutil
from .test_glb import _glb
from .test_rig import WEBXR
from .test_server import client  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "blender" / "import_glb.py"


def _blender_python() -> str:
    path = os.environ.get("MIMICGRASP_BLENDER_PYTHON") or str(ROOT / ".venv-blender" / "bin" / "python")
    if not Path(path).exists():
        pytest.skip(
            "Blender's bpy is not installed: python3.11 -m venv .venv-blender && "
            ".venv-blender/bin/pip install bpy==5.0.1"
        )
    return path


@pytest.mark.parametrize(("skeleton", "side"), [("mixamo", "right"), ("webxr", "left"), ("vrm", "left")])
def test_blender_imports_armature_skin_and_action(
    client: TestClient,  # noqa: F811
    tmp_path: Path,
    skeleton: str,
    side: str,
) -> None:
    python = _blender_python()
    fps, k = 24, 40
    body = {
        "object": {"shape": "cube", "scale": 0.8},
        "hand": {"side": side},
        "skeleton": skeleton,
        "fps": fps,
    }
    glb = _glb(client, body)
    path = tmp_path / "grasp.glb"
    path.write_bytes(glb)
    out = subprocess.run(
        [python, str(SCRIPT), str(path), str(fps), str(k)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    line = next((s for s in out.stdout.splitlines() if s.startswith("RESULT ")), None)
    assert line is not None, out.stdout[-2000:] + out.stderr[-2000:]
    got = json.loads(line[len("RESULT ") :])
    expected = WEBXR if skeleton == "webxr" else bone_names(skeleton, side)  # type: ignore[arg-type]
    assert len(got["armatures"]) == 1 and sorted(got["bones"]) == sorted(expected)
    assert got["modifiers"] == [["ARMATURE", got["armatures"][0]]]
    assert got["vertices"] >= 3000 and got["blended_fraction"] > 0.2
    assert set(bone_names(skeleton, side)) <= set(got["groups"])  # type: ignore[arg-type]
    assert got["action"] == "grasp"
    for name in bone_names(skeleton, side)[1:]:  # type: ignore[arg-type]
        assert f'pose.bones["{name}"].rotation_quaternion' in got["paths"]
    # Blender's skinned hand at sample k is ours: glTF (x, y, z) is Blender's (x, -z, y).
    doc, binary = glbutil.parse(glb)
    verts, _ = glbutil.skinned_hand(doc, binary, k)
    ours = verts[:, [0, 2, 1]] * [1.0, -1.0, 1.0]
    assert np.allclose(got["bounds"][0], ours.min(axis=0), atol=1e-3)
    assert np.allclose(got["bounds"][1], ours.max(axis=0), atol=1e-3)
