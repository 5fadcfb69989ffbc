"""The physical right hand, built with ``mujoco.MjSpec`` from the joint table and ONE table
of dimensions (docs/DESIGN.md section "Hand").

Dimensions: hand length HL = 0.187 m (wrist crease to middle fingertip, adult 50th
percentile). Phalanx lengths are Buchholz, Armstrong & Goldstein 1992 ("Anthropometric data
for describing the kinematics of the human hand", Ergonomics 35(3)) ratios of HL; the thumb's
proximal segment is its metacarpal (it moves at the CMC). Radii follow finger breadths of
the same population (about 2 cm at the proximal phalanx).

Hand frame (the palm body): origin at the wrist centre, X radial (toward the thumb),
Y distal (toward the fingers), Z = X x Y palmar (out of the palm). Metres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from .errors import InvalidHandError
from .joints import FINGERS, JOINTS, N_FINGERS

HAND_LENGTH_M = 0.187

# Buchholz et al. 1992, segment length / hand length: proximal, middle, distal.
_LENGTH_RATIO: dict[str, tuple[float, float, float]] = {
    "thumb": (0.251, 0.196, 0.158),
    "index": (0.245, 0.143, 0.097),
    "middle": (0.266, 0.170, 0.108),
    "ring": (0.244, 0.165, 0.107),
    "little": (0.204, 0.117, 0.093),
}
# Capsule radii (m): proximal, middle, distal.
_RADIUS: dict[str, tuple[float, float, float]] = {
    "thumb": (0.0120, 0.0105, 0.0095),
    "index": (0.0095, 0.0085, 0.0075),
    "middle": (0.0095, 0.0085, 0.0075),
    "ring": (0.0090, 0.0080, 0.0072),
    "little": (0.0082, 0.0072, 0.0066),
}
# Root (MCP, or the thumb's CMC) position in the hand frame, m. The MCP line is an arc:
# middle furthest from the wrist (HL minus the middle finger's phalanges).
_ROOT_POS: dict[str, tuple[float, float, float]] = {
    "thumb": (0.024, 0.024, 0.010),
    "index": (0.028, 0.083, 0.004),
    "middle": (0.009, 0.085, 0.004),
    "ring": (-0.010, 0.081, 0.004),
    "little": (-0.027, 0.073, 0.004),
}
# The thumb's root frame: its segment axis (Y) at rest points distal, radial and a little
# palmar; its pad (Z, the flexion side) faces the index finger and the palm.
_THUMB_Y = (0.55, 0.70, 0.45)
_THUMB_Z_HINT = (-0.80, 0.30, 0.50)

PALM_HALF = (0.040, 0.043, 0.013)  # box half-sizes, m (breadth 8 cm, thickness 2.6 cm)
PALM_MASS_KG = 0.5  # paper section 3
SEGMENT_MASS_KG = 0.03  # paper section 3, every finger segment
FINGERTIP_EXTRA_RADIUS = 0.0005  # tip sphere slightly proud of the distal capsule

# Finger-scale bounds (per segment): the paper's retargeting used 0.7x and 1.3x; we support
# a little beyond that. Outside it the hand self-intersects or cannot reach the object.
FINGER_SCALE_MIN = 0.6
FINGER_SCALE_MAX = 1.5

# Servo gains of the finger DoFs, per segment (N m / rad); see docs/DESIGN.md "Actuation".
SERVO_KP = (1.2, 0.7, 0.4)
SERVO_DAMPRATIO = 1.0
JOINT_ARMATURE = 2e-4  # kg m^2: rotor-like inertia that keeps the tiny distal links stable
JOINT_DAMPING = 0.01  # N m s / rad
MAX_DOF_SPEED = 6.0  # rad/s, bound of the action (METHOD section 7)


@dataclass(frozen=True)
class HandSpec:
    """Finger length scales, per finger (thumb..little) and segment (proximal..distal)."""

    finger_scale: tuple[tuple[float, float, float], ...] = ((1.0, 1.0, 1.0),) * N_FINGERS

    @staticmethod
    def from_scale(scale: float | Sequence[float] | Sequence[Sequence[float]]) -> HandSpec:
        """Accept one number, 5 numbers (per finger) or 5 x 3 numbers (per segment)."""
        table = _expand_scale(scale)
        for fi, row in enumerate(table):
            for si, v in enumerate(row):
                if not (math.isfinite(v) and FINGER_SCALE_MIN <= v <= FINGER_SCALE_MAX):
                    raise InvalidHandError(
                        f"finger_scale[{FINGERS[fi]}][{si}] must be a finite number in "
                        f"[{FINGER_SCALE_MIN}, {FINGER_SCALE_MAX}], got {v!r}"
                    )
        return HandSpec(table)

    def segment_length(self, finger: str, segment: int) -> float:
        fi = FINGERS.index(finger)
        return _LENGTH_RATIO[finger][segment] * HAND_LENGTH_M * self.finger_scale[fi][segment]

    def finger_length(self, finger: str) -> float:
        return sum(self.segment_length(finger, s) for s in range(3))

    def tip_radius(self, finger: str) -> float:
        return _RADIUS[finger][2] + FINGERTIP_EXTRA_RADIUS


def _expand_scale(
    scale: float | Sequence[float] | Sequence[Sequence[float]],
) -> tuple[tuple[float, float, float], ...]:
    def num(v: object, where: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
            raise InvalidHandError(f"{where} must be a number, got {v!r}")
        return float(v)

    if not isinstance(scale, Sequence):
        s = num(scale, "finger_scale")
        return ((s, s, s),) * N_FINGERS
    if len(scale) != N_FINGERS:
        raise InvalidHandError(
            f"finger_scale must be a number, {N_FINGERS} numbers (thumb to little finger) or "
            f"{N_FINGERS} lists of 3 (proximal, middle, distal); got {len(scale)} entries"
        )
    rows: list[tuple[float, float, float]] = []
    for fi, item in enumerate(scale):
        if isinstance(item, Sequence):
            if len(item) != 3:
                raise InvalidHandError(
                    f"finger_scale[{FINGERS[fi]}] must list 3 segment scales, got {len(item)}"
                )
            a, b, c = (num(v, f"finger_scale[{FINGERS[fi]}]") for v in item)
            rows.append((a, b, c))
        else:
            s = num(item, f"finger_scale[{FINGERS[fi]}]")
            rows.append((s, s, s))
    return tuple(rows)


# The paper's retargeting cases (section 5.3). "mixed" alternates 0.7x and 1.3x segments.
HAND_PRESETS: dict[str, HandSpec] = {
    "normal": HandSpec.from_scale(1.0),
    "short": HandSpec.from_scale(0.7),
    "long": HandSpec.from_scale(1.3),
    "mixed": HandSpec.from_scale(
        [[0.7, 1.3, 0.7], [1.3, 0.7, 1.3], [0.7, 1.3, 0.7], [1.3, 0.7, 1.3], [0.7, 1.3, 0.7]]
    ),
}


def _frame_quat(y_axis: Sequence[float], z_hint: Sequence[float]) -> np.ndarray:
    """Quaternion (w, x, y, z) of the frame whose Y is ``y_axis`` and Z is nearest ``z_hint``."""
    y = np.asarray(y_axis, float)
    y /= np.linalg.norm(y)
    z = np.asarray(z_hint, float)
    z = z - y * (z @ y)
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    mat = np.column_stack([x, y, z]).reshape(-1)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat)
    return quat


HAND_CONTYPE, HAND_CONAFFINITY = 1, 2  # hand geoms collide with object and table, not itself


def to_hand_frame(d: mujoco.MjData, palm: int, points: np.ndarray) -> np.ndarray:
    """World points float [k, 3] -> the hand frame (the palm body's, ``palm`` its id)."""
    rot = d.xmat[palm].reshape(3, 3)
    return (points - d.xpos[palm]) @ rot


def add_hand(parent: mujoco.MjsBody, hand: HandSpec) -> mujoco.MjsBody:
    """Add the palm and 15 finger segments under ``parent``; return the palm body.

    Joints and actuators are named after the joint table. Finger segments carry capsule
    colliders; each distal segment also carries the fingertip sphere ``<finger>_tip``.
    """
    palm = parent.add_body(name="palm", gravcomp=1.0)
    palm.add_geom(
        name="palm",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[0.0, PALM_HALF[1], 0.0],
        size=list(PALM_HALF),
        mass=PALM_MASS_KG,
        contype=HAND_CONTYPE,
        conaffinity=HAND_CONAFFINITY,
        rgba=[0.85, 0.68, 0.58, 1.0],
    )
    thumb_quat = _frame_quat(_THUMB_Y, _THUMB_Z_HINT)
    for finger in FINGERS:
        body = palm
        pos: list[float] = list(_ROOT_POS[finger])
        quat = list(thumb_quat) if finger == "thumb" else [1.0, 0.0, 0.0, 0.0]
        for joint in (j for j in JOINTS if j.finger == finger):
            body = _add_segment(body, hand, joint.name, finger, joint.segment, pos, quat)
            pos = [0.0, hand.segment_length(finger, joint.segment), 0.0]
            quat = [1.0, 0.0, 0.0, 0.0]
    return palm


def _add_segment(
    parent: mujoco.MjsBody,
    hand: HandSpec,
    name: str,
    finger: str,
    seg: int,
    pos: list[float],
    quat: list[float],
) -> mujoco.MjsBody:
    body = parent.add_body(name=name, pos=pos, quat=quat, gravcomp=1.0)
    joint = next(j for j in JOINTS if j.name == name)
    for dof in joint.dofs:
        body.add_joint(
            name=dof.name,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[1.0, 0.0, 0.0] if dof.axis == "x" else [0.0, 0.0, 1.0],
            range=[dof.lower, dof.upper],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=JOINT_ARMATURE,
            damping=JOINT_DAMPING,
        )
    length = hand.segment_length(finger, seg)
    radius = _RADIUS[finger][seg]
    rgba = [0.85, 0.68, 0.58, 1.0]
    if seg < 2:
        body.add_geom(
            name=f"{name}_capsule",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0.0, 0.0, 0.0, 0.0, length, 0.0],
            size=[radius, 0.0, 0.0],
            mass=SEGMENT_MASS_KG,
            contype=HAND_CONTYPE,
            conaffinity=HAND_CONAFFINITY,
            rgba=rgba,
        )
        return body
    # Distal: the capsule stops where the fingertip sphere starts so that the tip's outer
    # surface sits at the segment length; the sphere carries a share of the segment mass.
    tip_r = hand.tip_radius(finger)
    tip_y = length - tip_r
    body.add_geom(
        name=f"{name}_capsule",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[0.0, 0.0, 0.0, 0.0, tip_y, 0.0],
        size=[radius, 0.0, 0.0],
        mass=SEGMENT_MASS_KG * 0.7,
        contype=HAND_CONTYPE,
        conaffinity=HAND_CONAFFINITY,
        rgba=rgba,
    )
    body.add_geom(
        name=f"{finger}_tip",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        pos=[0.0, tip_y, 0.0],
        size=[tip_r, 0.0, 0.0],
        mass=SEGMENT_MASS_KG * 0.3,
        contype=HAND_CONTYPE,
        conaffinity=HAND_CONAFFINITY,
        rgba=[0.95, 0.55, 0.45, 1.0],
    )
    body.add_site(name=f"{finger}_tip", pos=[0.0, tip_y, 0.0])
    return body


def add_finger_actuators(spec: mujoco.MjSpec) -> None:
    """One integrated-velocity servo per DoF: ctrl is the DoF's velocity (rad/s, the
    paper's action), MuJoCo integrates it into the position target (the actuator's
    activation, limited to the joint range) and a PD servo tracks that target."""
    for joint in JOINTS:
        kp = SERVO_KP[joint.segment]
        for dof in joint.dofs:
            act = spec.add_actuator(name=dof.name, target=dof.name)
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.set_to_intvelocity(kp=kp, dampratio=SERVO_DAMPRATIO)
            act.ctrlrange = [-MAX_DOF_SPEED, MAX_DOF_SPEED]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.actrange = [dof.lower, dof.upper]
            act.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
