"""The drawn hand: one smooth skinned surface generated from a hand's own segment lengths
(docs/DESIGN.md "Drawn hand"). The capsules of hand.py stay the collision model; this mesh
is only what the GLB shows.

The surface is the zero level set of a signed distance field in the hand frame (metres; X
radial, Y distal, Z palmar): per finger a chain of capsules along its segments (radii from
the colliders, fingertip spheres at the ends), smoothly united (polynomial smooth minimum)
with a palm built of a flat core, the four metacarpals fanning from the wrist to the knuckles,
thenar and hypothenar pads, a thumb web and a wrist stub. Fingers are united with the palm,
never with each other, so neighbouring fingers stay separate surfaces down to their webs.
Marching cubes meshes the field, Taubin smoothing takes out the voxel steps.

Bind pose: every DoF at 0 except the proximal abductions, spread (``BIND_SPREAD_DEG``) so that
the fingers, which touch at rest, are meshed apart. Skinning weights fall off with the
distance to each bone beyond the nearest (``WEIGHT_FALLOFF_M``), over the bones of the
vertex's own finger and the palm, so vertices near a joint blend two or more bones.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from .hand import HandSpec, add_hand
from .joints import FINGERS, JOINTS

# Proximal abduction at the bind pose, degrees (positive is ulnar, joints.py).
BIND_SPREAD_DEG: dict[str, float] = {"thumb": 0.0, "index": -10.0, "middle": 0.0, "ring": 9.0, "little": 18.0}
VOXEL_M = 0.0024  # marching-cubes grid step
SMOOTH_ITERATIONS = 12  # Taubin passes
FINGER_BLEND_M = 0.003  # smooth-min radius along a finger (joints)
PALM_BLEND_M = 0.009  # smooth-min radius of a finger into the palm, and inside the palm
WEIGHT_FALLOFF_M = 0.006
BEHIND_PENALTY = 1.0
WEIGHT_DIFFUSION = 20  # passes over the surface (each edge is about VOXEL_M long)
MAX_INFLUENCES = 4  # glTF's JOINTS_0 / WEIGHTS_0
MESH_CACHE_SIZE = 64

N_BONES = 1 + len(JOINTS)  # the palm (the wrist bone), then the joint table


@dataclass(frozen=True, eq=False)
class HandMesh:
    """vertices, normals: float [v, 3] hand frame at the bind pose, m. faces: int [t, 3].
    bones: uint8 [v, 4], weights: float [v, 4] (sum 1). bind: float [16, 4, 4], each bone's
    hand-frame transform at the bind pose (bone order: palm, then the joint table).
    rest_pos: float [16, 3] m and rest_quat: float [16, 4] (w, x, y, z), each bone's
    transform in its parent's frame at the bind pose (the palm's is the identity).
    bind_qpos: float [nq] the hand model's qpos of the bind pose."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    bones: np.ndarray
    weights: np.ndarray
    bind: np.ndarray
    rest_pos: np.ndarray
    rest_quat: np.ndarray
    bind_qpos: np.ndarray


def parent_of(k: int) -> int:
    """Parent bone index of bone k (0 is the palm, the root: -1)."""
    if k == 0:
        return -1
    return 0 if JOINTS[k - 1].segment == 0 else k - 1


def hand_model(hand: HandSpec) -> mujoco.MjModel:
    """The hand alone (palm at the world origin, hand frame = world frame)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    add_hand(spec.worldbody, hand)
    return spec.compile()


def bone_bodies(m: mujoco.MjModel) -> list[int]:
    return [
        int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)) for n in ["palm", *(j.name for j in JOINTS)]
    ]


def bind_qpos(m: mujoco.MjModel) -> np.ndarray:
    q = np.zeros(m.nq)
    for j in JOINTS:
        for dof in j.dofs:
            if dof.axis == "z" and j.finger != "thumb":
                jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, dof.name)
                q[m.jnt_qposadr[jid]] = np.radians(BIND_SPREAD_DEG[j.finger])
    return q


def bone_transforms(m: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """float [16, 4, 4]: each bone's hand-frame transform at ``qpos`` (forward kinematics)."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    out = np.tile(np.eye(4), (N_BONES, 1, 1))
    for k, b in enumerate(bone_bodies(m)):
        out[k, :3, :3] = d.xmat[b].reshape(3, 3)
        out[k, :3, 3] = d.xpos[b]
    return out


@dataclass(frozen=True)
class _Capsule:
    """From a to b (hand frame, m), radius r."""

    a: np.ndarray
    b: np.ndarray
    r: float


def _finger_capsules(m: mujoco.MjModel, bind: np.ndarray) -> list[list[_Capsule]]:
    """Per finger (thumb..little), at the bind pose, read from the colliders: each segment's
    capsule from its origin to the next segment's (radius the collider's), then the
    fingertip sphere (a capsule of length 0) at the distal capsule's end."""
    bodies = bone_bodies(m)
    out: list[list[_Capsule]] = []
    for finger in FINGERS:
        chain: list[_Capsule] = []
        for k, j in enumerate(JOINTS, start=1):
            if j.finger != finger:
                continue
            rot, pos = bind[k, :3, :3], bind[k, :3, 3]
            geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == bodies[k]]
            cap = next(g for g in geoms if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE)
            tip = [g for g in geoms if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE]
            far = m.geom_pos[tip[0]] if tip else m.body_pos[bodies[k + 1]]
            chain.append(_Capsule(pos.copy(), rot @ far + pos, float(m.geom_size[cap][0])))
            if tip:
                c = rot @ m.geom_pos[tip[0]] + pos
                chain.append(_Capsule(c, c, float(m.geom_size[tip[0]][0])))
        out.append(chain)
    return out


def _capsule_sdf(p: np.ndarray, c: _Capsule) -> np.ndarray:
    ba = c.b - c.a
    pa = p - c.a
    h = np.clip(pa @ ba / max(float(ba @ ba), 1e-12), 0.0, 1.0)
    return np.linalg.norm(pa - h[..., None] * ba, axis=-1) - c.r


def _rounded_box_sdf(p: np.ndarray, centre: np.ndarray, half: np.ndarray, rounding: float) -> np.ndarray:
    q = np.abs(p - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(q.max(axis=-1), 0.0) - rounding


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (blend radius k, m): equals min(a, b) where |a - b| >= k."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


@dataclass(frozen=True)
class _Parts:
    """The field's pieces: the palm's own capsules and boxes, each finger's capsules, and
    the bones' axes (for the weights): per bone, a list of capsules of radius 0."""

    palm_capsules: list[_Capsule]
    palm_boxes: list[tuple[np.ndarray, np.ndarray, float]]
    fingers: list[list[_Capsule]]
    bone_axes: list[list[_Capsule]]


def _parts(m: mujoco.MjModel, bind: np.ndarray) -> _Parts:
    fingers = _finger_capsules(m, bind)
    root = {f: fingers[i][0] for i, f in enumerate(FINGERS)}
    v = np.array
    caps: list[_Capsule] = []
    palm_axes: list[_Capsule] = []
    for f in FINGERS[1:]:
        r = root[f]
        base = v([0.35 * r.a[0], 0.012, 0.0])
        head = r.a + v([0.0, -0.005, -0.002])
        caps.append(_Capsule(base, head, 1.05 * r.r))  # metacarpal, its head the knuckle
        caps.append(_Capsule(r.a + v([0.0, -0.002, -0.004]), r.a + v([0.0, -0.002, -0.004]), 1.1 * r.r))
        palm_axes.append(_Capsule(base, r.a + v([0.0, -0.010, 0.0]), 0.0))
    thumb = root["thumb"]
    along = thumb.b - thumb.a
    caps.append(_Capsule(v([0.012, 0.014, 0.008]), thumb.a + 0.45 * along + v([-0.006, 0.0, -0.006]), 0.012))
    caps.append(_Capsule(v([-0.019, 0.016, 0.006]), v([-0.025, 0.058, 0.006]), 0.0095))  # hypothenar
    caps.append(_Capsule(thumb.a + 0.75 * along, root["index"].a + v([0.0, -0.006, 0.0]), 0.0045))  # web
    x_lo, x_hi = root["little"].a[0] - 0.002, root["index"].a[0]
    y_hi = min(root[f].a[1] for f in FINGERS[1:]) - 0.010
    boxes = [
        (
            v([(x_lo + x_hi) / 2, (0.024 + y_hi) / 2, 0.0]),
            v([(x_hi - x_lo) / 2, (y_hi - 0.024) / 2, 0.006]),
            0.007,
        ),
        (v([0.0, -0.004, 0.0]), v([0.011, 0.014, 0.0]), 0.0135),  # wrist stub, oval
    ]
    palm_axes.append(_Capsule(v([0.0, -0.03, 0.0]), v([0.0, 0.02, 0.0]), 0.0))
    palm_axes.append(_Capsule(v([0.004, 0.0, 0.0]), thumb.a, 0.0))  # the carpals under the thumb
    axes = [palm_axes]
    for chain in fingers:
        axes += [[_Capsule(c.a, c.b, 0.0)] for c in chain[:2]]
        axes.append([_Capsule(chain[2].a, chain[3].a, 0.0)])
    return _Parts(caps, boxes, fingers, axes)


def _palm_field(p: np.ndarray, parts: _Parts) -> np.ndarray:
    field = np.min([_rounded_box_sdf(p, *box) for box in parts.palm_boxes], axis=0)
    for c in parts.palm_capsules:
        field = _smin(field, _capsule_sdf(p, c), PALM_BLEND_M)
    return field


def _finger_field(p: np.ndarray, chain: list[_Capsule]) -> np.ndarray:
    field = _capsule_sdf(p, chain[0])
    for c in chain[1:]:
        field = _smin(field, _capsule_sdf(p, c), FINGER_BLEND_M)
    return field


def _fields(p: np.ndarray, parts: _Parts) -> tuple[np.ndarray, np.ndarray]:
    """The palm's field [n] and each finger's [5, n] at points p [n, 3]."""
    return _palm_field(p, parts), np.stack([_finger_field(p, ch) for ch in parts.fingers])


def _surface_field(p: np.ndarray, parts: _Parts) -> np.ndarray:
    palm, fingers = _fields(p, parts)
    return np.min([_smin(palm, f, PALM_BLEND_M) for f in fingers], axis=0)


def _banded_field(axes: list[np.ndarray], parts: _Parts, coarse: int = 4) -> np.ndarray:
    """The surface field on the grid ``axes``, evaluated exactly only near the surface: first
    on every ``coarse``-th point; the field changes no faster than the distance (each piece
    is a distance, min and smooth-min keep the bound), so a fine point within a coarse
    block whose coarse value exceeds the block's diagonal has that value's sign, and marching
    cubes only reads values across a sign change."""
    shape = tuple(len(a) for a in axes)
    sub = [a[::coarse] for a in axes]
    grid_c = np.stack(np.meshgrid(*sub, indexing="ij"), axis=-1)
    field_c = _surface_field(grid_c.reshape(-1, 3), parts).reshape(grid_c.shape[:3])
    field = field_c
    for axis in range(3):
        field = np.repeat(field, coarse, axis=axis)
    field = field[: shape[0], : shape[1], : shape[2]].copy()
    near = np.abs(field) < (coarse - 1) * VOXEL_M * np.sqrt(3) + VOXEL_M
    idx = np.nonzero(near)
    points = np.column_stack([axes[i][idx[i]] for i in range(3)])
    field[idx] = _surface_field(points, parts)
    return field


def _march(parts: _Parts) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the surface field on a VOXEL_M grid over its bounds, then Taubin
    smoothing: vertices [v, 3] m, faces [t, 3] wound outward."""
    import trimesh
    from skimage.measure import marching_cubes

    caps = [c for chain in parts.fingers for c in chain] + parts.palm_capsules
    ends = np.array([e for c in caps for e in (c.a - c.r, c.a + c.r, c.b - c.r, c.b + c.r)])
    ends = np.vstack([ends, *((b[0] - b[1] - b[2], b[0] + b[1] + b[2]) for b in parts.palm_boxes)])
    lo, hi = ends.min(axis=0) - 3 * VOXEL_M, ends.max(axis=0) + 3 * VOXEL_M
    axes = [np.arange(lo[i], hi[i] + VOXEL_M, VOXEL_M) for i in range(3)]
    field = _banded_field(axes, parts)
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(VOXEL_M,) * 3)  # type: ignore[no-untyped-call]
    mesh = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    # Where the field is exactly 0 at grid points, marching cubes leaves zero-area slivers.
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh = max(mesh.split(only_watertight=False), key=lambda part: len(part.faces))
    trimesh.smoothing.filter_taubin(mesh, iterations=SMOOTH_ITERATIONS)  # type: ignore[no-untyped-call]
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _distance_to_bones(p: np.ndarray, parts: _Parts) -> np.ndarray:
    """float [v, 16]: distance of each point to each bone's axis, m; behind a finger bone's
    joint (against its direction) the distance counts 1 + BEHIND_PENALTY times, since a point
    there swings the other way when the joint turns and belongs to the parent."""
    out = []
    for k, axes in enumerate(parts.bone_axes):
        d = np.min([_capsule_sdf(p, c) for c in axes], axis=0)
        if k > 0:
            c = axes[0]
            along = (c.b - c.a) / np.linalg.norm(c.b - c.a)
            d = d + BEHIND_PENALTY * np.maximum(-(p - c.a) @ along, 0.0)
        out.append(d)
    return np.stack(out, axis=1)


def _weights(p: np.ndarray, faces: np.ndarray, parts: _Parts) -> tuple[np.ndarray, np.ndarray]:
    """Bones uint8 [v, 4] and weights float32 [v, 4]: a vertex of a finger blends its own
    finger's bones and the palm; one of the palm the palm and the five proximal bones. The
    weights then diffuse over the surface (WEIGHT_DIFFUSION passes of averaging with the
    neighbours), so that no edge spans a jump in weight (the valleys where two fingers meet
    the palm, the inside of a crease), which would turn triangles over."""
    palm, fingers = _fields(p, parts)
    part = np.argmin(np.vstack([palm[None], fingers]), axis=0)  # 0 palm, 1 + finger index
    allowed = np.zeros((len(p), N_BONES), dtype=bool)
    allowed[:, 0] = True
    for k, j in enumerate(JOINTS, start=1):
        fi = 1 + FINGERS.index(j.finger)
        allowed[:, k] = (part == fi) | ((part == 0) & (j.segment == 0))
    dist = np.where(allowed, _distance_to_bones(p, parts), np.inf)
    dense = np.exp(-(dist - dist.min(axis=1, keepdims=True)) / WEIGHT_FALLOFF_M)
    dense /= dense.sum(axis=1, keepdims=True)
    edges = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    degree = np.bincount(edges[:, 0], minlength=len(p)).astype(np.float64)[:, None]
    for _ in range(WEIGHT_DIFFUSION):
        around = np.zeros_like(dense)
        np.add.at(around, edges[:, 0], dense[edges[:, 1]])
        dense = 0.5 * dense + 0.5 * around / degree
    top = np.argsort(-dense, axis=1)[:, :MAX_INFLUENCES]
    w = np.take_along_axis(dense, top, axis=1)
    w = np.where(w < 0.01, 0.0, w)
    w /= w.sum(axis=1, keepdims=True)
    return top.astype(np.uint8), w.astype(np.float32)


def _rest_locals(bind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos, quat = np.zeros((N_BONES, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (N_BONES, 1))
    for k in range(1, N_BONES):
        local = np.linalg.inv(bind[parent_of(k)]) @ bind[k]
        pos[k] = local[:3, 3]
        mujoco.mju_mat2Quat(quat[k], local[:3, :3].reshape(-1))
    return pos, quat


@functools.lru_cache(maxsize=MESH_CACHE_SIZE)
def hand_mesh(hand: HandSpec) -> HandMesh:
    """The drawn, skinned hand of ``hand`` (cached per hand, like scene.build_scene)."""
    m = hand_model(hand)
    qpos = bind_qpos(m)
    bind = bone_transforms(m, qpos)
    parts = _parts(m, bind)
    verts, faces = _march(parts)
    bones, weights = _weights(verts, faces, parts)
    pos, quat = _rest_locals(bind)
    from .gltf import vertex_normals

    return HandMesh(verts, vertex_normals(verts, faces), faces, bones, weights, bind, pos, quat, qpos)


def skin(mesh: HandMesh, transforms: np.ndarray) -> np.ndarray:
    """Linear-blend skinning: vertices float [v, 3] for bone transforms float [16, 4, 4]
    (hand frame, as bone_transforms gives them)."""
    mats = transforms @ np.linalg.inv(mesh.bind)  # [16, 4, 4]
    blended = np.einsum("vk,vkij->vij", mesh.weights.astype(np.float64), mats[mesh.bones.astype(np.int64)])
    return np.einsum("vij,vj->vi", blended[:, :3, :3], mesh.vertices) + blended[:, :3, 3]
