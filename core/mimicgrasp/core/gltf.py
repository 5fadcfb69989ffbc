"""The animated GLB writer (glTF 2.0 binary): the skinned drawn hand (handmesh.py), the
object, the table and one animation ``grasp``.

Frames: everything is written in the simulation's Z-up world under one root node,
``mimicgrasp_root``, whose rotation (-90 degrees about X) turns it into glTF's +Y up: the one
conversion, in one place. Quaternions are glTF's (x, y, z, w) (see animation.py). The rest
pose is every node's own transform and the inverse bind matrices are its inverse (rig.py). A
left hand is the right one reflected through the world's x = 0 plane (docs/API.md "Left
hands"): each hand transform X becomes S X S with S = diag(-1, 1, 1), the hand's vertices
S v and its triangles' winding reverses.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .animation import Animation, mirror_quat
from .handmesh import hand_mesh
from .joints import FINGERS
from .rig import Side, Skeleton, bones, driven_names
from .scene import Scene

Root = Literal["world", "wrist"]
ROOT_ROTATION = [-math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)]  # Z up -> Y up
TABLE_HALF_M = (0.30, 0.30, 0.01)  # the drawn table: a slab whose top is z = 0
_S = np.diag([-1.0, 1.0, 1.0, 1.0])


def bone_names(skeleton: Skeleton, side: Side = "right") -> list[str]:
    """The driven bones: wrist first, then the 15 joints in table order."""
    return driven_names(skeleton, side)


@dataclass
class _Buffer:
    data: bytearray = field(default_factory=bytearray)
    views: list[dict[str, Any]] = field(default_factory=list)
    accessors: list[dict[str, Any]] = field(default_factory=list)

    def add(
        self, array: np.ndarray, kind: str, component: int, target: int | None = None, minmax: bool = False
    ) -> int:
        while len(self.data) % 4:
            self.data.append(0)
        raw = np.ascontiguousarray(array).tobytes()
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.data.extend(raw)
        self.views.append(view)
        acc: dict[str, Any] = {
            "bufferView": len(self.views) - 1,
            "componentType": component,
            "count": int(array.shape[0]),
            "type": kind,
        }
        if minmax:
            flat = array.reshape(array.shape[0], -1).astype(np.float64)
            acc["min"] = [float(v) for v in flat.min(axis=0)]
            acc["max"] = [float(v) for v in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


FLOAT, USHORT, UINT, UBYTE = 5126, 5123, 5125, 5121
ARRAY, ELEMENTS = 34962, 34963


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (numpy only)."""
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(verts)
    for k in range(3):
        np.add.at(out, faces[:, k], fn)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def _matrix_to_trs(m: np.ndarray) -> tuple[list[float], list[float]]:
    """A rigid 4 x 4 -> glTF translation and rotation (x, y, z, w)."""
    import mujoco

    wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, np.ascontiguousarray(m[:3, :3]).reshape(-1))
    return [float(v) for v in m[:3, 3]], [float(wxyz[1]), float(wxyz[2]), float(wxyz[3]), float(wxyz[0])]


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions, broadcasting."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _primitive(buf: _Buffer, verts: np.ndarray, norms: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
    index_type = (np.uint16, USHORT) if len(verts) < 65535 else (np.uint32, UINT)
    return {
        "attributes": {
            "POSITION": buf.add(verts.astype(np.float32), "VEC3", FLOAT, ARRAY, minmax=True),
            "NORMAL": buf.add(
                (norms / np.linalg.norm(norms, axis=1, keepdims=True)).astype(np.float32),
                "VEC3",
                FLOAT,
                ARRAY,
            ),
        },
        "indices": buf.add(faces.reshape(-1).astype(index_type[0]), "SCALAR", index_type[1], ELEMENTS),
    }


def _object_mesh(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from . import objmesh

    if scene.obj.mesh is not None:  # the user's own surface, not the hulls it collides as
        return objmesh.of_mesh(scene.obj)
    g = scene.object_geom
    return objmesh.of_geom(int(scene.model.geom_type[g]), scene.model.geom_size[g])


def _palm_world(side: Side) -> np.ndarray:
    """The wrist bone's transform in the Z-up world at the bind pose (palm down, at 0)."""
    from .wrist import PALM_DOWN_QUAT

    w, x, y, z = PALM_DOWN_QUAT
    out = np.eye(4)
    out[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return _S @ out @ _S if side == "left" else out


def _hand_nodes(
    scene: Scene, skeleton: Skeleton, side: Side, first: int
) -> tuple[list[dict[str, Any]], list[np.ndarray], dict[int, int]]:
    """The skeleton's nodes (numbered from ``first``), the inverse bind matrices, and the
    node of each driven bone."""
    mesh = hand_mesh(scene.hand)
    rig = bones(mesh, scene.hand, skeleton, side)

    def mirror(m: np.ndarray) -> np.ndarray:
        return _S @ m @ _S if side == "left" else m

    palm = _palm_world(side)
    nodes: list[dict[str, Any]] = []
    ibms: list[np.ndarray] = []
    driven: dict[int, int] = {}
    for i, b in enumerate(rig):
        local = palm if b.parent < 0 else mirror(b.local)
        t, r = _matrix_to_trs(local)
        nodes.append({"name": b.name, "translation": t, "rotation": r})
        ibms.append(np.linalg.inv(palm @ mirror(b.bind)))
        if b.driven is not None:
            driven[b.driven] = first + i
    for i, b in enumerate(rig):
        if b.parent >= 0:
            nodes[b.parent].setdefault("children", []).append(first + i)
    return nodes, ibms, driven


def _hand_primitive(buf: _Buffer, scene: Scene, side: Side, skin_index: dict[int, int]) -> dict[str, Any]:
    mesh = hand_mesh(scene.hand)
    palm = _palm_world("right")
    verts = mesh.vertices @ palm[:3, :3].T
    norms = mesh.normals @ palm[:3, :3].T
    faces = mesh.faces
    if side == "left":
        verts, norms, faces = verts * [-1.0, 1.0, 1.0], norms * [-1.0, 1.0, 1.0], faces[:, ::-1]
    prim = _primitive(buf, verts, norms, faces)
    lookup = np.array([skin_index[k] for k in range(len(skin_index))], dtype=np.uint8)
    joints = lookup[mesh.bones]
    joints[mesh.weights == 0] = 0  # unused slots point at joint 0 with weight 0
    prim["attributes"]["JOINTS_0"] = buf.add(joints, "VEC4", UBYTE, ARRAY)
    prim["attributes"]["WEIGHTS_0"] = buf.add(mesh.weights, "VEC4", FLOAT, ARRAY)
    prim["material"] = 0
    return prim


def _material(
    name: str, rgb: tuple[float, float, float], roughness: float, double: bool = False
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "name": name,
        "pbrMetallicRoughness": {
            "baseColorFactor": [*rgb, 1.0],
            "metallicFactor": 0.0,
            "roughnessFactor": roughness,
        },
    }
    if double:
        out["doubleSided"] = True
    return out


def write_glb(
    scene: Scene,
    anim: Animation,
    skeleton: Skeleton = "native",
    extras: dict[str, Any] | None = None,
    side: Side = "right",
    root: Root = "world",
) -> bytes:
    """The GLB bytes of one grasp. ``anim`` is already the side's and the root's
    (animation.from_trajectory); ``root="wrist"`` writes no wrist track."""
    from . import objmesh

    buf = _Buffer()
    # Nodes: 0 root, 1 hand mesh (skinned, at the scene root as glTF asks), 2.. bones, then object, table.
    bone0 = 2
    hand_nodes, ibms, driven = _hand_nodes(scene, skeleton, side, bone0)
    skin_joints = [bone0 + i for i in range(len(hand_nodes))]
    skin_index = {k: skin_joints.index(n) for k, n in driven.items()}
    hand_prim = _hand_primitive(buf, scene, side, skin_index)
    obj_prim = {**_primitive(buf, *_object_mesh(scene)), "material": 1}
    table_v, table_n, table_f = objmesh.box(np.array(TABLE_HALF_M))
    table_prim = {**_primitive(buf, table_v - [0.0, 0.0, TABLE_HALF_M[2]], table_n, table_f), "material": 2}
    nodes: list[dict[str, Any]] = [
        {"name": "mimicgrasp_root", "rotation": ROOT_ROTATION, "children": [bone0]},
        {"name": "hand", "mesh": 0, "skin": 0},
        *hand_nodes,
    ]
    obj_node = len(nodes)
    nodes.append({"name": "object", "mesh": 1})
    nodes.append({"name": "table", "mesh": 2})
    nodes[0]["children"] += [obj_node, obj_node + 1]

    samplers, channels = _tracks(buf, scene, anim, side, root, driven, obj_node)
    skin_ibm = buf.add(np.array([m.T.reshape(-1) for m in ibms], dtype=np.float32), "MAT4", FLOAT)
    names = bone_names(skeleton, side)
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "MimicGrasp"},
        "scene": 0,
        "scenes": [{"name": "grasp", "nodes": [0, 1]}],
        "nodes": nodes,
        "meshes": [
            {"name": "hand", "primitives": [hand_prim]},
            {"name": "object", "primitives": [obj_prim]},
            {"name": "table", "primitives": [table_prim]},
        ],
        "skins": [
            {"name": "hand", "joints": skin_joints, "skeleton": bone0, "inverseBindMatrices": skin_ibm}
        ],
        "materials": [
            _material("skin", (0.80, 0.60, 0.50), 0.55),
            _material("object", (0.25, 0.55, 0.85), 0.4),
            _material("table", (0.55, 0.45, 0.35), 0.8),
        ],
        "animations": [{"name": "grasp", "samplers": samplers, "channels": channels}],
        "extras": {
            "joint_order": names[1:],
            "fingers": list(FINGERS),
            "side": side,
            "root": root,
            "units": "metres, radians, seconds",
            "up": "+Y (root node rotates the simulation's Z-up world)",
            **(extras or {}),
        },
    }
    return _pack(doc, buf)


def _tracks(
    buf: _Buffer, scene: Scene, anim: Animation, side: Side, root: Root, driven: dict[int, int], obj_node: int
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    t_acc = buf.add(anim.time.astype(np.float32), "SCALAR", FLOAT, minmax=True)
    samplers: list[dict[str, Any]] = []
    channels: list[dict[str, Any]] = []

    def track(node: int, path: str, values: np.ndarray) -> None:
        kind = "VEC4" if path == "rotation" else "VEC3"
        samplers.append(
            {
                "input": t_acc,
                "output": buf.add(values.astype(np.float32), kind, FLOAT),
                "interpolation": "LINEAR",
            }
        )
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    if root == "world":
        track(driven[0], "translation", anim.wrist_pos)
        track(driven[0], "rotation", anim.wrist_quat)
    m = scene.model
    for k in range(1, len(driven)):
        # The joint's rotation composes with its body's zero-angle frame (not the bind pose's).
        wxyz = m.body_quat[scene.joint_body[k - 1]]
        zero = np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])
        if side == "left":
            zero = mirror_quat(zero)
        local = _qmul(np.broadcast_to(zero, anim.joint_quat[:, k - 1].shape), anim.joint_quat[:, k - 1])
        track(driven[k], "rotation", local / np.linalg.norm(local, axis=-1, keepdims=True))
    track(obj_node, "translation", anim.object_pos)
    track(obj_node, "rotation", anim.object_quat)
    if root == "wrist":
        track(obj_node + 1, "translation", anim.table_pos)
    return samplers, channels


def _pack(doc: dict[str, Any], buf: _Buffer) -> bytes:
    while len(buf.data) % 4:
        buf.data.append(0)
    doc["buffers"] = [{"byteLength": len(buf.data)}]
    doc["bufferViews"] = buf.views
    doc["accessors"] = buf.accessors
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(buf.data)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<I4s", len(js), b"JSON"),
            js,
            struct.pack("<I4s", len(buf.data), b"BIN\x00"),
            bytes(buf.data),
        ]
    )
