"""The animated GLB: the Khronos validator, structure, and agreement with the JSON."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from mimicgrasp.core.gltf import bone_names
from mimicgrasp.core.joints import JOINTS

from . import glbutil
from .test_server import client  # noqa: F401  (fixture; policy_dir is conftest's)

ROOT = Path(__file__).resolve().parents[1]
VALIDATOR = ROOT / "web" / "validate.mjs"


def _glb(c: TestClient, body: dict[str, object]) -> bytes:
    r = c.post("/grasp", json=body, headers={"Accept": "model/gltf-binary"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary"
    return r.content


CASES = [
    ("sphere", 0.3, 1.0),
    ("sphere", 0.75, 0.7),
    ("sphere", 1.2, 1.3),
    ("cube", 0.5, 1.0),
    ("cube", 1.0, [0.7, 1.3, 0.7, 1.3, 0.7]),
    ("cylinder", 0.75, 1.0),
    ("cylinder", 1.2, [[0.7, 1.3, 0.7]] * 5),
]


def test_validator_reports_no_errors_or_warnings(client: TestClient, tmp_path: Path) -> None:  # noqa: F811
    if shutil.which("node") is None or not (ROOT / "web" / "node_modules" / "gltf-validator").exists():
        pytest.fail("the glTF validator is missing: run `make test` (it installs web/ with npm ci)")
    paths = []
    for i, (shape, scale, fs) in enumerate(CASES):
        skeleton = "mixamo" if i % 2 else "native"
        body = {
            "object": {"shape": shape, "scale": scale},
            "hand": {"finger_scale": fs},
            "skeleton": skeleton,
            "fps": 24,
        }
        path = tmp_path / f"{i}.glb"
        path.write_bytes(_glb(client, body))
        paths.append(path)
    out = subprocess.run(
        ["node", str(VALIDATOR), *map(str, paths)], capture_output=True, text=True, check=False
    )
    reports = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(reports) == len(CASES), out.stderr
    for rep in reports:
        assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, rep
    assert out.returncode == 0


def test_structure_and_rotations_match_json(client: TestClient) -> None:  # noqa: F811
    body = {"object": {"shape": "cube", "scale": 0.8}, "fps": 30}
    js = client.post("/grasp", json=body).json()
    doc, binary = glbutil.parse(_glb(client, body))
    names = [n["name"] for n in doc["nodes"]]
    assert all(b in names for b in bone_names("native"))
    skin = doc["skins"][0]
    assert len(skin["joints"]) == 1 + len(JOINTS)
    (anim,) = doc["animations"]
    assert anim["name"] == "grasp"
    assert {s["interpolation"] for s in anim["samplers"]} == {"LINEAR"}
    t_acc = doc["accessors"][anim["samplers"][0]["input"]]
    times = glbutil.accessor(doc, binary, anim["samplers"][0]["input"])
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    assert t_acc["min"] == [0.0] and t_acc["max"][0] == pytest.approx(js["frames"]["time"][-1])
    q_json = np.array(js["frames"]["joint_quat"])
    checked = 0
    for ch in anim["channels"]:
        node = doc["nodes"][ch["target"]["node"]]
        if ch["target"]["path"] != "rotation" or node["name"] not in bone_names("native")[1:]:
            continue
        values = glbutil.accessor(doc, binary, anim["samplers"][ch["sampler"]]["output"])
        assert np.allclose(np.linalg.norm(values, axis=1), 1.0, atol=1e-6)
        assert np.all(np.sum(values[1:] * values[:-1], axis=1) >= 0)  # hemisphere-continuous
        k = bone_names("native").index(node["name"]) - 1
        if node["rotation"] == [0.0, 0.0, 0.0, 1.0]:  # no rest rotation: the track is the JSON's
            assert np.allclose(values, q_json[:, k], atol=1e-5)
            checked += 1
    assert checked >= 14  # every joint but the thumb's root
    assert doc["extras"]["metrics"] == js["metrics"]
    assert doc["extras"]["joint_order"] == bone_names("native")[1:]


def test_mixamo_names_survive_three_js_sanitising(client: TestClient) -> None:  # noqa: F811
    doc, _ = glbutil.parse(_glb(client, {"object": {"shape": "sphere", "scale": 0.7}, "skeleton": "mixamo"}))
    names = {n["name"] for n in doc["nodes"]}
    assert "mixamorigRightHandIndex1" in names and "mixamorigRightHandPinky3" in names
    assert not any(ch in n for n in names for ch in "[].:/ ")


def test_format_query_and_vary(client: TestClient) -> None:  # noqa: F811
    r = client.get("/grasp", params={"shape": "sphere", "scale": 0.7, "format": "glb"})
    assert r.status_code == 200 and r.content[:4] == b"glTF" and r.headers["vary"] == "Accept"


def test_three_js_gltfloader_finds_the_clip(client: TestClient, tmp_path: Path) -> None:  # noqa: F811
    paths = []
    for skeleton in ("native", "mixamo"):
        path = tmp_path / f"{skeleton}.glb"
        path.write_bytes(_glb(client, {"object": {"shape": "cylinder", "scale": 0.9}, "skeleton": skeleton}))
        paths.append(path)
    out = subprocess.run(
        ["node", str(ROOT / "web" / "three_check.mjs"), *map(str, paths)],
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    for line, skeleton in zip(out.stdout.splitlines(), ("native", "mixamo"), strict=True):
        found = json.loads(line)
        (clip,) = found["clips"]
        assert clip["name"] == "grasp"
        assert clip["duration"] == pytest.approx(3.6, abs=1e-5)
        names = bone_names(skeleton)  # type: ignore[arg-type]
        expected = [
            f"{names[0]}.position",
            f"{names[0]}.quaternion",
            *(f"{n}.quaternion" for n in names[1:]),
            "object.position",
            "object.quaternion",
        ]
        assert clip["tracks"] == expected  # three.js kept every node name intact
        assert found["bones"] == names and found["skinned"] == 1
