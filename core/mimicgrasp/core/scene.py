"""Scenes: one pure, cached function of (hand spec, object spec) -> compiled model.

A ``Scene`` holds the read-only ``MjModel`` shared by every rollout of that pair and the
indices the environment needs; each rollout makes its own ``MjData``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .approach import Approach, top
from .config import SOLVER, TIMESTEP_S
from .hand import HandSpec, add_finger_actuators, add_hand
from .joints import DOF_NAMES, FINGERS, JOINT_NAMES
from .objects import ObjectSpec, add_object, add_table
from .wrist import WRIST_AXES, WRIST_DAMPRATIO, WRIST_KP

SCENE_CACHE_SIZE = 512


@dataclass(frozen=True, eq=False)  # identity hash: scenes are cached, one per spec pair
class Scene:
    hand: HandSpec
    obj: ObjectSpec
    model: mujoco.MjModel
    dof_qpos: np.ndarray  # int [20]: qpos address of each finger DoF, joint-table order
    dof_qvel: np.ndarray  # int [20]
    finger_act: np.ndarray  # int [20]: actuator ids of the finger servos
    wrist_act: np.ndarray  # int [3]
    wrist_qpos: np.ndarray  # int [3]
    joint_body: np.ndarray  # int [15]: body id moved by each joint
    tip_geom: np.ndarray  # int [5]
    tip_site: np.ndarray  # int [5]
    tip_mass: np.ndarray  # float [5], kg (eq. 14 weights)
    palm_body: int
    object_body: int
    object_geom: int  # the first of the object's geoms (one, or a mesh's hulls)
    object_ngeom: int  # how many: ids object_geom .. object_geom + object_ngeom - 1
    object_qpos: int  # address of the object's free joint (pos 3, quat 4)
    table_geom: int
    hand_geoms: np.ndarray  # int [n]: every collider of the hand
    # Lookups by contact pair, index geom1 * (ngeom + 1) + geom2 (env.sense reads a contact
    # list with one lookup): the finger whose tip touches the object, else -1; whether the
    # pair is the object and a collider of the hand.
    pair_tip: np.ndarray  # int [(ngeom + 1) ** 2]
    pair_hand_object: np.ndarray  # bool [(ngeom + 1) ** 2]
    tip_mass_sum: float
    pair_stride: np.ndarray  # int [2]: (ngeom + 1, 1), contact geom pair -> pair index
    tip_geom_ids: tuple[int, ...]  # tip_geom as Python ints (mj_geomDistance's arguments)
    approach: Approach  # the wrist's (approach.py); today's from above unless one was given


def _physics_spec() -> mujoco.MjSpec:
    """An empty spec with the episode's physics options (config.py)."""
    spec = mujoco.MjSpec()
    spec.modelname = "mimicgrasp"
    spec.compiler.degree = False  # every angle in this code base is in radians
    spec.option.timestep = TIMESTEP_S
    spec.option.integrator = SOLVER.integrator
    spec.option.cone = SOLVER.cone
    spec.option.impratio = SOLVER.impratio
    spec.option.iterations = SOLVER.iterations
    spec.option.ls_iterations = SOLVER.ls_iterations
    spec.option.jacobian = SOLVER.jacobian
    return spec


# A mesh comes to rest (settled_quat): simulated alone on the table from where it is placed
# until it moves slower than these for SETTLE_STILL_S, or for SETTLE_MAX_S at most.
SETTLE_MAX_S = 3.0
SETTLE_STILL_S = 0.2
SETTLE_SPEED_M_S = 2e-3  # of its centre
SETTLE_SPIN_RAD_S = 2e-2
# Rotated less than this from where it was placed, it rested there: placed_quat exactly.
SETTLE_KEEP_RAD = 0.02


@functools.lru_cache(maxsize=SCENE_CACHE_SIZE)
def settled_quat(obj: ObjectSpec) -> np.ndarray:
    """float64 [4], (w, x, y, z): the rotation a mesh form comes to rest at on the table,
    simulated alone with the episode's physics from ``obj.placed_quat``, its lowest point on
    the table, at rest (docs/DESIGN.md "Object model"); ``placed_quat`` itself where it
    turns less than ``SETTLE_KEEP_RAD`` (it was resting). A mirrored mesh's is the mirror
    image of its original's (mirror.py), so a left hand's grasp stays the exact mirror."""
    if obj.mirrored:  # the original's, reflected
        from .mirror import FLIP_WXYZ, mirror_object  # (mirror builds on the scene, through rollout)

        return np.asarray(settled_quat(mirror_object(obj))) * FLIP_WXYZ
    placed = obj.placed_quat
    spec = _physics_spec()
    add_table(spec.worldbody)
    start = np.array([0.0, 0.0, obj.lowest_below_centre(placed)])
    add_object(spec.worldbody, obj, spec, pose=(start, placed))
    m = spec.compile()
    d = mujoco.MjData(m)
    check = max(1, round(0.02 / m.opt.timestep))  # every 20 ms
    still_for = 0.0
    for _ in range(round(SETTLE_MAX_S / (check * m.opt.timestep))):  # (one still rolling then rests there)
        mujoco.mj_step(m, d, nstep=check)
        if not np.isfinite(d.qpos).all():
            return placed  # (the episode's own divergence guard will say more)
        speed, spin = np.linalg.norm(d.qvel[:3]), np.linalg.norm(d.qvel[3:6])
        still_for = (
            still_for + check * m.opt.timestep
            if speed < SETTLE_SPEED_M_S and spin < SETTLE_SPIN_RAD_S
            else 0.0
        )
        if still_for >= SETTLE_STILL_S:
            break
    q = d.qpos[3:7] / np.linalg.norm(d.qpos[3:7])
    turned = 2.0 * math.acos(min(1.0, abs(float(q @ placed))))
    return placed if turned < SETTLE_KEEP_RAD else q.copy()


def build_spec(hand: HandSpec, obj: ObjectSpec, approach: Approach | None = None) -> mujoco.MjSpec:
    spec = _physics_spec()
    world = spec.worldbody
    world.add_light(pos=[0.0, -0.3, 0.8], dir=[0.0, 0.3, -0.8])
    add_table(world, obj.solid)
    add_object(world, obj, spec)
    # The mount turned by the approach, its slides world-aligned (docs/DESIGN.md "Approaches").
    a = approach or top(obj, hand)
    mount = world.add_body(name="wrist", pos=list(a.start), quat=list(a.quat))
    to_mount = a.rotation.T  # a world axis in the mount's frame
    for k, (axis_name, axis) in enumerate(WRIST_AXES.items()):
        local = list(axis) if a.legacy else to_mount[:, k].tolist()
        mount.add_joint(name=f"wrist_{axis_name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=local)
    palm = add_hand(mount, hand)
    palm.pos = [0.0, 0.0, 0.0]
    for axis_name in WRIST_AXES:
        act = spec.add_actuator(name=f"wrist_{axis_name}", target=f"wrist_{axis_name}")
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=WRIST_KP, dampratio=WRIST_DAMPRATIO)
    add_finger_actuators(spec)
    return spec


@functools.lru_cache(maxsize=SCENE_CACHE_SIZE)
def build_scene(hand: HandSpec, obj: ObjectSpec, approach: Approach | None = None) -> Scene:
    """``approach`` None: today's from above (``approach.top``)."""
    model = build_spec(hand, obj, approach).compile()
    return _index(hand, obj, model, approach)


def _index(hand: HandSpec, obj: ObjectSpec, m: mujoco.MjModel, approach: Approach | None = None) -> Scene:
    def jid(name: str) -> int:
        return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name))

    def oid(kind: mujoco.mjtObj, name: str) -> int:
        return int(mujoco.mj_name2id(m, kind, name))

    dof_j = [jid(n) for n in DOF_NAMES]
    wrist_j = [jid(f"wrist_{a}") for a in WRIST_AXES]
    palm = oid(mujoco.mjtObj.mjOBJ_BODY, "palm")
    obj_body = oid(mujoco.mjtObj.mjOBJ_BODY, "object")
    tip_geom = np.array([oid(mujoco.mjtObj.mjOBJ_GEOM, f"{f}_tip") for f in FINGERS])
    hand_bodies = {palm} | {oid(mujoco.mjtObj.mjOBJ_BODY, n) for n in JOINT_NAMES}
    hand_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in hand_bodies])
    # By geom id (one extra last entry for "no geom"): fingertip index or -1; hand collider.
    geom_tip = np.full(m.ngeom + 1, -1)
    geom_tip[tip_geom] = np.arange(len(tip_geom))
    geom_is_hand = np.zeros(m.ngeom + 1, dtype=bool)
    geom_is_hand[hand_geoms] = True
    og, ong, g1 = int(m.body_geomadr[obj_body]), int(m.body_geomnum[obj_body]), m.ngeom + 1
    pair_tip = np.full((g1, g1), -1)
    pair_hand_object = np.zeros((g1, g1), dtype=bool)
    for g in range(og, og + ong):
        pair_tip[g, :], pair_tip[:, g] = geom_tip, geom_tip
        pair_hand_object[g, :], pair_hand_object[:, g] = geom_is_hand, geom_is_hand
    tip_mass = np.array([m.body_mass[m.geom_bodyid[g]] for g in tip_geom])
    return Scene(
        hand=hand,
        obj=obj,
        model=m,
        dof_qpos=np.array([m.jnt_qposadr[j] for j in dof_j]),
        dof_qvel=np.array([m.jnt_dofadr[j] for j in dof_j]),
        finger_act=np.array([oid(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in DOF_NAMES]),
        wrist_act=np.array([oid(mujoco.mjtObj.mjOBJ_ACTUATOR, f"wrist_{a}") for a in WRIST_AXES]),
        wrist_qpos=np.array([m.jnt_qposadr[j] for j in wrist_j]),
        joint_body=np.array([oid(mujoco.mjtObj.mjOBJ_BODY, n) for n in JOINT_NAMES]),
        tip_geom=tip_geom,
        tip_site=np.array([oid(mujoco.mjtObj.mjOBJ_SITE, f"{f}_tip") for f in FINGERS]),
        tip_mass=tip_mass,
        palm_body=palm,
        object_body=obj_body,
        object_geom=og,
        object_ngeom=ong,
        object_qpos=int(m.jnt_qposadr[jid("object")]),
        table_geom=oid(mujoco.mjtObj.mjOBJ_GEOM, "table"),
        hand_geoms=hand_geoms,
        pair_tip=pair_tip.ravel(),
        pair_hand_object=pair_hand_object.ravel(),
        tip_mass_sum=float(tip_mass.sum()),
        pair_stride=np.array([g1, 1], dtype=np.int32),
        tip_geom_ids=tuple(int(g) for g in tip_geom),
        approach=approach or top(obj, hand),
    )
