"""Read a GLB back (for tests): the JSON document and any accessor as a numpy array."""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

_TYPES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_DTYPES = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}


def parse(glb: bytes) -> tuple[dict[str, Any], bytes]:
    magic, version, length = struct.unpack_from("<4sII", glb, 0)
    assert magic == b"glTF" and version == 2 and length == len(glb)
    jlen, jtype = struct.unpack_from("<I4s", glb, 12)
    assert jtype == b"JSON"
    doc = json.loads(glb[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<I4s", glb, 20 + jlen)
    assert btype == b"BIN\x00"
    return doc, glb[28 + jlen : 28 + jlen + blen]


def accessor(doc: dict[str, Any], binary: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    width = _TYPES[acc["type"]]
    dtype = _DTYPES[acc["componentType"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    data = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=start)
    return data.reshape(acc["count"], width) if width > 1 else data


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def node_matrices(doc: dict[str, Any], binary: bytes, frame: int | None) -> list[np.ndarray]:
    """Every node's world matrix (glTF's Y-up world) at sample ``frame`` of the first
    animation (None: the rest pose, the nodes' own transforms)."""
    local: list[dict[str, np.ndarray]] = [
        {
            "translation": np.array(n.get("translation", [0.0, 0.0, 0.0])),
            "rotation": np.array(n.get("rotation", [0.0, 0.0, 0.0, 1.0])),
        }
        for n in doc["nodes"]
    ]
    if frame is not None:
        anim = doc["animations"][0]
        for ch in anim["channels"]:
            values = accessor(doc, binary, anim["samplers"][ch["sampler"]]["output"])
            local[ch["target"]["node"]][ch["target"]["path"]] = values[frame].astype(np.float64)
    world: list[np.ndarray | None] = [None] * len(doc["nodes"])

    def visit(i: int, parent: np.ndarray) -> None:
        m = np.eye(4)
        m[:3, :3] = _quat_matrix(local[i]["rotation"])
        m[:3, 3] = local[i]["translation"]
        world[i] = parent @ m
        for c in doc["nodes"][i].get("children", []):
            visit(c, world[i])  # type: ignore[arg-type]

    for root in doc["scenes"][0]["nodes"]:
        visit(root, np.eye(4))
    return [w if w is not None else np.eye(4) for w in world]


def skinned_hand(doc: dict[str, Any], binary: bytes, frame: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The skinned hand's vertices [v, 3] (Y-up world, m) at ``frame``, and its triangles."""
    node = next(n for n in doc["nodes"] if "skin" in n)
    skin = doc["skins"][node["skin"]]
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    pos = accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    joints = accessor(doc, binary, prim["attributes"]["JOINTS_0"]).astype(np.int64)
    weights = accessor(doc, binary, prim["attributes"]["WEIGHTS_0"]).astype(np.float64)
    ibm = accessor(doc, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    world = node_matrices(doc, binary, frame)
    mats = np.array([world[j] for j in skin["joints"]]) @ ibm
    blend = np.einsum("vk,vkij->vij", weights, mats[joints])
    verts = np.einsum("vij,vj->vi", blend[:, :3, :3], pos) + blend[:, :3, 3]
    faces = accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
    return verts, faces
