"""The GLB's skeletons, sides and roots: names, rest pose with inverse bind matrices, the
left hand as the exact mirror image, hand-local clips, and objects drawn as themselves."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient

from mimicgrasp.core.rig import driven_names

from . import glbutil
from .test_glb import _glb
from .test_server import client  # noqa: F401  (fixture)

WEBXR = [
    "wrist",
    *(f"thumb-{s}" for s in ("metacarpal", "phalanx-proximal", "phalanx-distal", "tip")),
    *(
        f"{f}-finger-{s}" if f != "pinky" else f"pinky-finger-{s}"
        for f in ("index", "middle", "ring", "pinky")
        for s in ("metacarpal", "phalanx-proximal", "phalanx-intermediate", "phalanx-distal", "tip")
    ),
]


def _doc(c: TestClient, **body: object) -> tuple[dict, bytes]:  # type: ignore[type-arg]
    return glbutil.parse(_glb(c, {"object": {"shape": "sphere", "scale": 0.7}, "fps": 20, **body}))


def test_engine_names(client: TestClient) -> None:  # noqa: F811
    doc, _ = _doc(client, skeleton="webxr")
    skin = doc["skins"][0]
    assert sorted(doc["nodes"][j]["name"] for j in skin["joints"]) == sorted(WEBXR)
    vrm = driven_names("vrm", "left")
    assert vrm[:4] == ["leftHand", "leftThumbMetacarpal", "leftThumbProximal", "leftThumbDistal"]
    assert vrm[-1] == "leftLittleDistal" and "leftIndexIntermediate" in vrm
    doc, _ = _doc(client, skeleton="mixamo", hand={"side": "left"})
    names = {n["name"] for n in doc["nodes"]}
    assert "mixamorigLeftHandPinky3" in names and not any("Right" in n for n in names)
    assert driven_names("native", "left")[0] == "wrist_l"


@pytest.mark.parametrize("skeleton", ["native", "mixamo", "webxr", "vrm"])
@pytest.mark.parametrize("side", ["right", "left"])
def test_rest_pose_is_the_nodes_own_and_inverts_the_bind(
    client: TestClient,  # noqa: F811
    skeleton: str,
    side: str,
) -> None:
    doc, binary = _doc(client, skeleton=skeleton, hand={"side": side})
    node = next(n for n in doc["nodes"] if "skin" in n)
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    bind = glbutil.accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    rest, _ = glbutil.skinned_hand(doc, binary, None)
    root = glbutil.node_matrices(doc, binary, None)[0]
    rest_local = (np.linalg.inv(root)[:3, :3] @ rest.T).T
    assert np.abs(rest_local - bind).max() < 1e-5  # inverse bind matrices = inverse rest pose
    weights = glbutil.accessor(doc, binary, prim["attributes"]["WEIGHTS_0"])
    assert ((weights > 0.2).sum(axis=1) >= 2).mean() > 0.2  # blended, not rigid


def test_left_hand_is_the_exact_mirror_of_the_right(client: TestClient) -> None:  # noqa: F811
    obj = {"shape": "cylinder", "scale": 0.9, "position": [0.03, -0.01], "yaw": 0.4}
    mirrored = {**obj, "position": [-0.03, -0.01], "yaw": -0.4}
    right = client.post("/grasp", json={"object": mirrored}).json()
    left = client.post("/grasp", json={"object": obj, "hand": {"side": "left"}}).json()
    assert left["metrics"] == right["metrics"]
    flip = np.array([-1.0, 1.0, 1.0])
    for key in ("wrist_pos", "object_pos"):
        assert np.allclose(np.array(left["frames"][key]), np.array(right["frames"][key]) * flip, atol=1e-6)
    assert np.allclose(left["frames"]["dof"], right["frames"]["dof"])
    doc_l, bin_l = glbutil.parse(_glb(client, {"object": obj, "hand": {"side": "left"}, "skeleton": "vrm"}))
    doc_r, bin_r = glbutil.parse(_glb(client, {"object": mirrored, "skeleton": "vrm"}))
    for frame in (0, 40, 80):
        vl, fl = glbutil.skinned_hand(doc_l, bin_l, frame)
        vr, fr = glbutil.skinned_hand(doc_r, bin_r, frame)
        assert np.abs(vl - vr * flip).max() < 2e-5  # glTF's x is the world's x
        assert np.array_equal(fl, fr[:, ::-1])  # reflected, so wound the other way
        nl = glbutil.node_matrices(doc_l, bin_l, frame)
        names = [n["name"] for n in doc_l["nodes"]]
        obj_l = nl[names.index("object")][:3, 3]
        obj_r = glbutil.node_matrices(doc_r, bin_r, frame)[names.index("object")][:3, 3]
        assert np.allclose(obj_l, obj_r * flip, atol=1e-6)


def test_wrist_root_keeps_the_wrist_still_and_moves_the_object(client: TestClient) -> None:  # noqa: F811
    body = {"object": {"shape": "cube", "scale": 0.8}, "fps": 20}
    world = client.post("/grasp", json=body).json()["frames"]
    local = client.post("/grasp", json={**body, "root": "wrist"}).json()["frames"]
    assert np.allclose(local["wrist_pos"], 0.0)
    rel = np.array(world["object_pos"]) - np.array(world["wrist_pos"])
    assert np.allclose(local["object_pos"], rel, atol=2e-6)
    doc, binary = glbutil.parse(_glb(client, {**body, "root": "wrist", "skeleton": "mixamo"}))
    wrist = next(i for i, n in enumerate(doc["nodes"]) if n["name"] == "mixamorigRightHand")
    assert all(ch["target"]["node"] != wrist for ch in doc["animations"][0]["channels"])  # no wrist track
    mats = [glbutil.node_matrices(doc, binary, f)[wrist] for f in (0, 30, 60)]
    assert all(np.allclose(m, mats[0]) for m in mats)
    table = next(i for i, n in enumerate(doc["nodes"]) if n["name"] == "table")
    for f in (0, 30, len(world["time"]) - 1):
        seen = (
            np.linalg.inv(glbutil.node_matrices(doc, binary, None)[0])
            @ glbutil.node_matrices(doc, binary, f)[table]
        )
        assert np.allclose(seen[:3, 3], -np.array(world["wrist_pos"][f]), atol=2e-6)  # the table moves


def test_objects_have_hard_edges_and_the_table_is_a_slab(client: TestClient) -> None:  # noqa: F811
    for shape, expect in (("cube", 24), ("cylinder", None), ("sphere", None)):
        doc, binary = _doc(client, object={"shape": shape, "scale": 0.8})
        prim = doc["meshes"][1]["primitives"][0]
        v = glbutil.accessor(doc, binary, prim["attributes"]["POSITION"])
        n = glbutil.accessor(doc, binary, prim["attributes"]["NORMAL"])
        if expect is not None:
            assert len(v) == expect
            assert np.allclose(np.abs(n).max(axis=1), 1.0)  # every normal is a face's axis
        if shape == "cylinder":
            h = np.abs(v[:, 2]).max()
            caps = np.isclose(np.abs(v[:, 2]), h) & np.isclose(np.abs(n[:, 2]), 1.0)
            assert caps.sum() >= 2 * 48  # flat caps, with their own vertices
            side = ~np.isclose(np.abs(n[:, 2]), 1.0)
            assert np.allclose(n[side, 2], 0.0)  # the side is smooth and radial
        if shape == "sphere":
            assert np.allclose(n, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-5)
    table = glbutil.accessor(doc, binary, doc["meshes"][2]["primitives"][0]["attributes"]["POSITION"])
    assert len(table) == 24 and table[:, 2].max() == pytest.approx(0.0, abs=1e-7)
    assert table[:, 2].min() < -0.005  # a slab: its underside is a face of its own
    assert math.isclose(float(table[:, 0].max()), 0.3, abs_tol=1e-6)
