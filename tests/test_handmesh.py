"""The drawn hand: one smooth closed surface from the hand's own segment lengths, blended
skinning, and no fold or tear at any joint in any frame of the test grid."""

from __future__ import annotations

import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh

from mimicgrasp.core import handmesh
from mimicgrasp.core.hand import HAND_PRESETS, HandSpec
from mimicgrasp.core.joints import DOF_NAMES, FINGERS, JOINTS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import rollout

ROOT = Path(__file__).resolve().parents[1]
FOLD_TOLERANCE_M = 0.001  # a vertex pushed this far out along its normal must be outside


@pytest.mark.parametrize("preset", sorted(HAND_PRESETS))
def test_one_closed_smooth_surface_per_hand(preset: str) -> None:
    hand = HAND_PRESETS[preset]
    mesh = handmesh.hand_mesh(hand)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert len(mesh.vertices) >= 3000
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    assert len(tm.split(only_watertight=False)) == 1  # one surface: palm and fingers united
    assert np.allclose(mesh.weights.sum(axis=1), 1.0, atol=1e-6) and np.all(mesh.weights >= 0)
    # Each finger reaches its own fingertip: the mesh's farthest point along the finger's
    # direction lies within a voxel or two of the fingertip sphere's far side.
    m = handmesh.hand_model(hand)
    tips = handmesh.bone_transforms(m, mesh.bind_qpos)
    for fi, finger in enumerate(FINGERS):
        k = 1 + 3 * fi + 2
        axis = tips[k, :3, 1]
        far = tips[k, :3, 3] + axis * hand.segment_length(finger, 2)
        own = mesh.bones[:, 0] == k
        reach = float(np.max((mesh.vertices[own] - tips[k, :3, 3]) @ axis))
        assert reach == pytest.approx(float((far - tips[k, :3, 3]) @ axis), abs=0.0025), finger


def test_longer_fingers_make_a_longer_mesh() -> None:
    short, long = handmesh.hand_mesh(HAND_PRESETS["short"]), handmesh.hand_mesh(HAND_PRESETS["long"])
    grow = HAND_PRESETS["long"].finger_length("middle") - HAND_PRESETS["short"].finger_length("middle")
    assert long.vertices[:, 1].max() - short.vertices[:, 1].max() == pytest.approx(grow, abs=0.003)
    assert handmesh.hand_mesh(HAND_PRESETS["long"]) is long  # cached per hand


def test_vertices_near_a_joint_blend_two_or_more_bones() -> None:
    mesh = handmesh.hand_mesh(HandSpec())
    for k, j in enumerate(JOINTS, start=1):
        centre = mesh.bind[k, :3, 3]
        near = np.linalg.norm(mesh.vertices - centre, axis=1) < 0.016
        blended = (mesh.weights[near] > 0.2).sum(axis=1) >= 2
        assert near.sum() > 10 and blended.mean() > 0.3, j.name


def _winding(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Generalised winding number of points [p, 3] w.r.t. triangles [t, 3, 3] (1 inside a
    closed surface, 0 outside): the sum of their solid angles over 4 pi."""
    a, b, c = (tri[None, :, i] - points[:, None] for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("ptk,ptk->pt", a, b) * lc + np.einsum("ptk,ptk->pt", b, c) * la
    den += np.einsum("ptk,ptk->pt", c, a) * lb
    return np.sum(2 * np.arctan2(det, den), axis=1) / (4 * np.pi)


def _qpos(m: mujoco.MjModel, dof: np.ndarray) -> np.ndarray:
    q = np.zeros(m.nq)
    for name, v in zip(DOF_NAMES, dof, strict=True):
        q[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = v
    return q


GRID = [
    ("sphere", 0.75, "normal"),
    ("cube", 1.0, "short"),
    ("cylinder", 1.2, "long"),
    ("sphere", 0.3, "mixed"),
]


@pytest.mark.parametrize(("shape", "scale", "preset"), GRID)
def test_no_fold_or_tear_in_any_frame(shape: str, scale: float, preset: str) -> None:
    hand = HAND_PRESETS[preset]
    policy = OnnxPolicy(ROOT / "policies" / "default.onnx")
    traj = rollout(policy, ObjectSpec(shape, scale), hand, reward=False).trajectory
    mesh = handmesh.hand_mesh(hand)
    m = handmesh.hand_model(hand)
    faces = mesh.faces
    bind_tri = mesh.vertices[faces]
    bind_n = np.cross(bind_tri[:, 1] - bind_tri[:, 0], bind_tri[:, 2] - bind_tri[:, 0])
    dominant = mesh.bones[:, 0].astype(int)
    finger_of_bone = np.array([-1, *(FINGERS.index(j.finger) for j in JOINTS)])
    part = finger_of_bone[dominant]  # -1 palm, else the finger
    crease = np.zeros(len(mesh.vertices), dtype=bool)
    for k in range(1, 1 + len(JOINTS)):
        crease |= np.linalg.norm(mesh.vertices - mesh.bind[k, :3, 3], axis=1) < 0.014
    flexion = traj.dof.sum(axis=1)
    deep = {int(np.argmax(flexion)), len(flexion) - 1}  # the most flexed frame, the held one
    for t in range(len(traj.dof)):
        transforms = handmesh.bone_transforms(m, _qpos(m, traj.dof[t]))
        verts = handmesh.skin(mesh, transforms)
        tri = verts[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        # A triangle turns over when its normal leaves the half-space of its bind normal
        # carried by the skinning's own blended rotation.
        mats = (transforms @ np.linalg.inv(mesh.bind))[:, :3, :3]
        blend = np.einsum("vk,vkij->vij", mesh.weights.astype(np.float64), mats[mesh.bones.astype(int)])
        expected = np.einsum("tij,tj->ti", blend[faces].mean(axis=1), bind_n)
        flipped = np.einsum("ti,ti->t", n, expected) <= 0
        assert not flipped.any(), f"step {t}: {int(flipped.sum())} triangles turned over"
        if t not in deep:
            continue
        # Fold-through at the joints: crease vertices pushed out by the tolerance must lie
        # outside the surface of their own finger and the palm (other fingers may touch).
        normals = trimesh.Trimesh(verts, faces, process=False).vertex_normals
        for fi in range(len(FINGERS)):
            pts = crease & (part == fi)
            keep = np.isin(part[faces[:, 0]], [-1, fi])
            w = _winding(verts[pts] + FOLD_TOLERANCE_M * normals[pts], tri[keep])
            assert w.max() < 0.5, f"step {t}, {FINGERS[fi]}: {int((w >= 0.5).sum())} vertices inside"


def test_the_mesh_is_built_once_per_hand() -> None:
    hand = HandSpec.from_scale([1.1, 0.9, 1.0, 1.2, 0.8])
    t0 = time.perf_counter()
    first = handmesh.hand_mesh(hand)
    t1 = time.perf_counter()
    again = handmesh.hand_mesh(HandSpec.from_scale([1.1, 0.9, 1.0, 1.2, 0.8]))
    t2 = time.perf_counter()
    assert again is first and (t2 - t1) < 0.01 < (t1 - t0)


def test_the_banded_field_is_the_full_field_near_the_surface() -> None:
    m = handmesh.hand_model(HandSpec())
    parts = handmesh._parts(m, handmesh.bone_transforms(m, handmesh.bind_qpos(m)))
    axes = [np.arange(-0.06, 0.04, handmesh.VOXEL_M) for _ in range(3)]
    banded = handmesh._banded_field(axes, parts)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    full = handmesh._surface_field(grid.reshape(-1, 3), parts).reshape(grid.shape[:3])
    assert np.array_equal(np.sign(banded), np.sign(full))
    near = np.abs(full) < 2 * handmesh.VOXEL_M
    assert near.sum() > 1000 and np.array_equal(banded[near], full[near])
