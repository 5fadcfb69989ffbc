"""The animated GLB writer (glTF 2.0 binary): a skinned hand, the object, the table and one
animation ``grasp``.

Frames: everything is written in the simulation's Z-up world under one root node,
``mimicgrasp_root``, whose rotation (-90 degrees about X) turns it into glTF's +Y up: the one
conversion, in one place. Quaternions are glTF's (x, y, z, w) (see animation.py).
Skinning is rigid: each vertex follows the segment it belongs to, bind pose = joints at 0.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any, Literal

import mujoco
import numpy as np

from .animation import Animation
from .joints import FINGERS, JOINTS
from .scene import Scene

Skeleton = Literal["native", "mixamo"]
ROOT_ROTATION = [-math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)]  # Z up -> Y up
_MIXAMO_FINGER = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "little": "Pinky"}


def bone_names(skeleton: Skeleton) -> list[str]:
    """Wrist first, then the 15 joints in table order. Mixamo's names lose their ':' since
    three.js strips it from node names (as its FBX loader does: ``mixamorigRightHand``)."""
    if skeleton == "native":
        return ["wrist", *(j.name for j in JOINTS)]
    return [
        "mixamorigRightHand",
        *(f"mixamorigRightHand{_MIXAMO_FINGER[j.finger]}{j.segment + 1}" for j in JOINTS),
    ]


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


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (numpy only; trimesh's own want scipy)."""
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(verts)
    for k in range(3):
        np.add.at(out, faces[:, k], fn)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def _mesh_geometry(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bind-pose vertices [v, 3] (world, Z up, wrist at the origin), normals, bone index per
    vertex [v], triangle indices [t, 3]."""
    import trimesh

    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    bodies = [scene.palm_body, *scene.joint_body.tolist()]
    origin = d.xpos[scene.palm_body].copy()
    verts, norms, bones, faces = [], [], [], []
    count = 0
    for g in scene.hand_geoms.tolist():
        size = m.geom_size[g]
        gtype = m.geom_type[g]
        if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
            mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[10, 10])
        elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
            mesh = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
        else:
            mesh = trimesh.creation.box(extents=2 * size[:3])
        rot = d.geom_xmat[g].reshape(3, 3)
        verts.append(np.asarray(mesh.vertices) @ rot.T + d.geom_xpos[g] - origin)
        norms.append(_vertex_normals(np.asarray(mesh.vertices), np.asarray(mesh.faces)) @ rot.T)
        bones.append(np.full(len(mesh.vertices), bodies.index(int(m.geom_bodyid[g]))))
        faces.append(np.asarray(mesh.faces) + count)
        count += len(mesh.vertices)
    return np.vstack(verts), np.vstack(norms), np.concatenate(bones), np.vstack(faces)


def _bind_transforms(scene: Scene) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Per bone (wrist + 15): local translation, local rotation (x, y, z, w) and the inverse
    bind matrix, all at the bind pose with the wrist at the origin of the Z-up world."""
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    bodies = [scene.palm_body, *scene.joint_body.tolist()]
    origin = d.xpos[scene.palm_body].copy()
    trans, rots, ibms = [], [], []
    for k, b in enumerate(bodies):
        if k == 0:
            trans.append(np.zeros(3))
            wxyz = d.xquat[b]
        else:
            trans.append(m.body_pos[b].copy())
            wxyz = m.body_quat[b]
        rots.append(np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]]))
        world = np.eye(4)
        world[:3, :3] = d.xmat[b].reshape(3, 3)
        world[:3, 3] = d.xpos[b] - origin
        ibms.append(np.linalg.inv(world))
    return trans, rots, ibms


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
        "indices": buf.add(faces.reshape(-1).astype(np.uint32), "SCALAR", UINT, ELEMENTS),
    }


def primitive_mesh(geom_type: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A MuJoCo primitive's triangle mesh in its own frame, m: (vertices [n, 3], faces [k, 3]).
    ``size`` is MuJoCo's geom size (half extents; radius; radius and half length along z)."""
    import trimesh

    g = mujoco.mjtGeom
    if geom_type == g.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=size[0])
    elif geom_type == g.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2 * np.asarray(size[:3]))
    elif geom_type == g.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=32)
    elif geom_type == g.mjGEOM_CAPSULE:  # trimesh's height: between the two sphere centres
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[32, 32])
    elif geom_type == g.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        mesh.apply_scale(np.asarray(size[:3]))
    else:
        raise ValueError(f"no mesh for MuJoCo geom type {geom_type}")
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _object_mesh(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    g = scene.object_geom
    verts, faces = primitive_mesh(int(scene.model.geom_type[g]), scene.model.geom_size[g])
    return verts, _vertex_normals(verts, faces), faces


def write_glb(
    scene: Scene, anim: Animation, skeleton: Skeleton = "native", extras: dict[str, Any] | None = None
) -> bytes:
    """The GLB bytes of one grasp."""
    buf = _Buffer()
    names = bone_names(skeleton)
    trans, rots, ibms = _bind_transforms(scene)
    verts, norms, bone, faces = _mesh_geometry(scene)
    hand_prim = _primitive(buf, verts, norms, faces)
    joints = np.zeros((len(bone), 4), dtype=np.uint8)
    joints[:, 0] = bone
    weights = np.zeros((len(bone), 4), dtype=np.float32)
    weights[:, 0] = 1.0
    hand_prim["attributes"]["JOINTS_0"] = buf.add(joints, "VEC4", UBYTE, ARRAY)
    hand_prim["attributes"]["WEIGHTS_0"] = buf.add(weights, "VEC4", FLOAT, ARRAY)
    hand_prim["material"] = 0
    ov, on, of = _object_mesh(scene)
    obj_prim = {**_primitive(buf, ov, on, of), "material": 1}
    table = np.array([[-0.3, -0.3, 0.0], [0.3, -0.3, 0.0], [0.3, 0.3, 0.0], [-0.3, 0.3, 0.0]])
    table_prim = {
        **_primitive(buf, table, np.tile([0.0, 0.0, 1.0], (4, 1)), np.array([[0, 1, 2], [0, 2, 3]])),
        "material": 2,
    }

    # Nodes: 0 root, 1 hand mesh (skinned, at the scene root as glTF asks), 2.. bones, then object, table.
    bone0 = 2
    nodes: list[dict[str, Any]] = [
        {"name": "mimicgrasp_root", "rotation": ROOT_ROTATION, "children": [bone0]},
        {"name": "hand", "mesh": 0, "skin": 0},
    ]
    children: dict[int, list[int]] = {i: [] for i in range(len(names))}
    parent_of = {0: -1}
    for k, j in enumerate(JOINTS, start=1):
        parent_of[k] = 0 if j.segment == 0 else k - 1
        children[parent_of[k]].append(k)
    for k, name in enumerate(names):
        node: dict[str, Any] = {
            "name": name,
            "translation": [float(v) for v in trans[k]],
            "rotation": [float(v) for v in rots[k]],
        }
        if children[k]:
            node["children"] = [bone0 + c for c in children[k]]
        nodes.append(node)
    obj_node = len(nodes)
    nodes.append({"name": "object", "mesh": 1})
    nodes.append({"name": "table", "mesh": 2})
    nodes[0]["children"] += [obj_node, obj_node + 1]

    times = anim.time.astype(np.float32)
    t_acc = buf.add(times, "SCALAR", FLOAT, minmax=True)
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

    track(bone0, "translation", anim.wrist_pos)
    track(bone0, "rotation", anim.wrist_quat)
    for k in range(1, len(names)):
        local = _qmul(np.broadcast_to(rots[k], anim.joint_quat[:, k - 1].shape), anim.joint_quat[:, k - 1])
        track(bone0 + k, "rotation", local / np.linalg.norm(local, axis=-1, keepdims=True))
    track(obj_node, "translation", anim.object_pos)
    track(obj_node, "rotation", anim.object_quat)

    skin_ibm = buf.add(np.array([m.T.reshape(-1) for m in ibms], dtype=np.float32), "MAT4", FLOAT)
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
            {
                "name": "hand",
                "joints": [bone0 + k for k in range(len(names))],
                "skeleton": bone0,
                "inverseBindMatrices": skin_ibm,
            }
        ],
        "materials": [
            {
                "name": "skin",
                "pbrMetallicRoughness": {"baseColorFactor": [0.85, 0.68, 0.58, 1.0], "metallicFactor": 0.0},
            },
            {
                "name": "object",
                "pbrMetallicRoughness": {"baseColorFactor": [0.25, 0.55, 0.85, 1.0], "metallicFactor": 0.0},
            },
            {
                "name": "table",
                "pbrMetallicRoughness": {"baseColorFactor": [0.55, 0.45, 0.35, 1.0], "metallicFactor": 0.0},
            },
        ],
        "animations": [{"name": "grasp", "samplers": samplers, "channels": channels}],
        "extras": {
            "joint_order": names[1:],
            "fingers": list(FINGERS),
            "units": "metres, radians, seconds",
            "up": "+Y (root node rotates the simulation's Z-up world)",
            **(extras or {}),
        },
    }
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
