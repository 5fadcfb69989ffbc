"""The reward of METHOD section 8, eq. 4-14, term by term (docs/DESIGN.md "Reward").

Every term comes back by name; imitation terms lie in [0, 1], penalty terms in [-1, 0].
The normalisers max(.) are the largest deviation that still counts (docs/DESIGN.md): for the
pose, the deviation at which a frame stops matching the reference in eq. 15 (d_min); for the
fingertip and centroid distances, the object's size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .hand import MAX_DOF_SPEED
from .joints import JOINTS, N_DOFS
from .metrics import D_MIN
from .wrist import LIFT_HEIGHT_M


@dataclass(frozen=True)
class RewardWeights:
    w_p: float = 0.4  # eq. 6
    w_v: float = 0.2  # eq. 6
    w_e: float = 0.4  # eq. 6
    w_rho: float = 0.25  # eq. 10
    w_c: float = 0.5  # eq. 10
    w_a: float = 0.25  # eq. 10
    phi_trans: float = 0.4  # eq. 5, section 5
    hang_phase: float = 0.6  # eq. 12
    hang_penalty: float = 0.2  # eq. 12, per fingertip
    hold_drift_cap: float = LIFT_HEIGHT_M  # m, r_h normaliser: the wrist's lift height
    # r_pen: penetration up to pen_free is the soft contacts' own give (a firm grip on the
    # median ball sinks about 1 mm); beyond it the term falls to -1 over pen_span.
    pen_free: float = 0.001  # m
    pen_span: float = 0.002  # m: -1 from 3 mm


@dataclass(frozen=True)
class RewardSetting:
    """How w^I and w^G of eq. 4 are set: constants, or w^G by the ramp of eq. 5.

    ``w_hold`` weighs the hold term r_h and ``w_pen`` the penetration term r_pen (both
    beyond the paper, docs/DESIGN.md "Reward"); the paper's four settings leave them at 0,
    so their total is eq. 4 exactly."""

    name: str
    w_imitation: float
    w_adaptive: float
    adaptive_schedule: Literal["constant", "ramp"] = "constant"
    w_hold: float = 0.0
    w_pen: float = 0.0

    def weights(self, phase: float, w: RewardWeights) -> tuple[float, float]:
        if self.adaptive_schedule == "constant":
            return self.w_imitation, self.w_adaptive
        return self.w_imitation, self.w_adaptive * min(phase / w.phi_trans, 1.0)


# The paper's four settings (Table 2 and Fig. 6).
SETTINGS: dict[str, RewardSetting] = {
    "imitation": RewardSetting("imitation", 1.0, 0.0),
    "adaptation": RewardSetting("adaptation", 0.0, 1.0),
    "deepmimic": RewardSetting("deepmimic", 1.0, 1.0),
    "ours": RewardSetting("ours", 1.0, 1.0, "ramp"),
    # The product's: ours plus the hold term, which rewards the physical check the paper
    # does not make (the object must stay in the hand while the wrist lifts it).
    "ours-hold": RewardSetting("ours-hold", 1.0, 1.0, "ramp", w_hold=0.1),
    # ours-hold plus the penetration term: hold the object without sinking into it.
    "ours-grip": RewardSetting("ours-grip", 1.0, 1.0, "ramp", w_hold=0.1, w_pen=0.2),
    # ours-grip with half the adaptive weight, for a last stage: the fingers close on the
    # object less far past the reference (the large-object preset; docs/TRAINING.md).
    "ours-track": RewardSetting("ours-track", 1.0, 0.5, "ramp", w_hold=0.1, w_pen=0.2),
    # Imitation with the hold and penetration terms and no adaptive term, for the pinched
    # objects (wrist.py): the paper's adaptive terms ask all five fingertips to touch and
    # their centroid to meet the object's, a power grasp, where a pinch uses two. The hold
    # term weighs five times ours-grip's: closing thumb and index the centimetre past the
    # reference that a pinch takes costs about 0.1 a step of imitation (r_e), as much as
    # dropping the object cost at a hold weight of 0.1, and a run trained so let go of it
    # (docs/TRAINING.md).
    "pinch": RewardSetting("pinch", 1.0, 0.0, w_hold=0.5, w_pen=0.2),
}
PAPER_SETTINGS: tuple[str, ...] = ("imitation", "adaptation", "deepmimic", "ours")
WEIGHTS = RewardWeights()

# Start of each joint's DoFs in the 20-vector, for per-joint norms by np.add.reduceat.
JOINT_START = np.cumsum([0] + [len(j.dofs) for j in JOINTS[:-1]])


def _per_joint_norm(dev: np.ndarray) -> float:
    """sum_i ||dev||^i over the 15 joints, for dev float [20]."""
    return float(np.sum(np.sqrt(np.add.reduceat(dev * dev, JOINT_START))))


# The per-DoF deviation at which a frame stops matching in eq. 15: 20 DoFs each off by
# delta have a squared distance of 20 delta^2 = d_min.
POSE_TOLERANCE_RAD = float(np.sqrt(D_MIN / N_DOFS))
# eq. 7 normaliser: every DoF off by that tolerance (2.70 rad summed over the joints).
MAX_POSE_DEV = _per_joint_norm(np.full(N_DOFS, POSE_TOLERANCE_RAD))
# eq. 8 normaliser: every DoF at full speed against a reference at full speed.
MAX_VEL_DEV = _per_joint_norm(np.full(N_DOFS, 2.0 * MAX_DOF_SPEED))


@dataclass(frozen=True)
class RewardInputs:
    """Everything the reward reads at step t (hand frame for positions).

    dof, ref_dof: float [20] rad. dof_vel, ref_dof_vel: float [20] rad/s.
    tips, ref_tips: float [5, 3] m, fingertip centres, the reference's by forward
    kinematics of the reference pose on this hand. tip_distance: float [5] m, to the
    object's surface. touching: bool [5]. centroid_distance: m (eq. 3). max_tip_error:
    float [5] m, the largest possible fingertip error (twice each finger's reach).
    """

    phase: float
    dof: np.ndarray
    ref_dof: np.ndarray
    dof_vel: np.ndarray
    ref_dof_vel: np.ndarray
    tips: np.ndarray
    ref_tips: np.ndarray
    tip_distance: np.ndarray
    touching: np.ndarray
    centroid_distance: float
    finger_length: np.ndarray
    object_size: float
    object_drift: float = 0.0
    """m: the object's displacement in the palm frame since the lift began (0 before)."""
    penetration: float = 0.0
    """m: the deepest hand-object contact at this step (the metric max_penetration_mm's)."""


def reward_terms(x: RewardInputs, setting: RewardSetting, w: RewardWeights = WEIGHTS) -> dict[str, float]:
    """Named terms of eq. 4-13; ``total`` = w_I * R_I + w_G * R_G (+ w_hold * r_h + w_pen * r_pen) exactly.

    r_h (beyond the paper): -(object drift in the palm frame since lift start) / 10 cm,
    capped at -1: the hold check of metrics.py as a dense reward. r_pen (beyond the paper):
    -(penetration beyond ``pen_free``) / ``pen_span``, capped at -1: the penetration check,
    likewise."""
    r_p = max(0.0, 1.0 - _per_joint_norm(x.dof - x.ref_dof) / MAX_POSE_DEV)  # eq. 7
    r_v = max(0.0, 1.0 - _per_joint_norm(x.dof_vel - x.ref_dof_vel) / MAX_VEL_DEV)  # eq. 8
    tip_err = np.linalg.norm(x.tips - x.ref_tips, axis=1)
    # eq. 9: a finger turned by the pose tolerance at its root moves its tip by about
    # length x tolerance; that, summed over the fingers, is the normaliser.
    r_e = max(0.0, 1.0 - float(tip_err.sum() / (POSE_TOLERANCE_RAD * x.finger_length.sum())))
    size = x.object_size
    free = ~x.touching
    d = np.minimum(np.maximum(x.tip_distance, 0.0), size)
    r_rho = -float(np.sum(d * free)) / (len(d) * size)  # eq. 11, each fingertip capped at D
    r_c = -min(x.centroid_distance, size) / size  # eq. 13: like eta (eq. 16), capped at 1
    hanging = x.phase >= w.hang_phase
    r_a = -w.hang_penalty * float(np.sum(free)) if hanging else 0.0  # eq. 12
    r_imitation = w.w_p * r_p + w.w_v * r_v + w.w_e * r_e  # eq. 6
    r_adaptive = w.w_rho * r_rho + w.w_c * r_c + w.w_a * r_a  # eq. 10
    w_i, w_g = setting.weights(x.phase, w)  # eq. 5
    r_h = -min(x.object_drift, w.hold_drift_cap) / w.hold_drift_cap
    r_pen = -min(max(x.penetration - w.pen_free, 0.0), w.pen_span) / w.pen_span
    return {
        "r_p": r_p,
        "r_v": r_v,
        "r_e": r_e,
        "r_rho": r_rho,
        "r_c": r_c,
        "r_a": r_a,
        "imitation": r_imitation,
        "adaptive": r_adaptive,
        "w_imitation": w_i,
        "w_adaptive": w_g,
        "r_h": r_h,
        "w_hold": setting.w_hold,
        "r_pen": r_pen,
        "w_pen": setting.w_pen,
        # eq. 4, plus the terms beyond the paper (0 x r + 0.0 leaves eq. 4's sum bit for bit)
        "total": w_i * r_imitation + w_g * r_adaptive + setting.w_hold * r_h + setting.w_pen * r_pen,
    }


TERM_RANGES: dict[str, tuple[float, float]] = {
    "r_p": (0.0, 1.0),
    "r_v": (0.0, 1.0),
    "r_e": (0.0, 1.0),
    "r_rho": (-1.0, 0.0),
    "r_c": (-1.0, 0.0),
    "r_a": (-1.0, 0.0),
    "imitation": (0.0, 1.0),
    "adaptive": (-1.0, 0.0),
    "w_imitation": (0.0, 1.0),
    "w_adaptive": (0.0, 1.0),
    "r_h": (-1.0, 0.0),
    "w_hold": (0.0, 1.0),
    "r_pen": (-1.0, 0.0),
    "w_pen": (0.0, 1.0),
    "total": (-3.0, 1.0),
}
TERM_NAMES: tuple[str, ...] = tuple(TERM_RANGES)  # reward_terms' keys, in order


def kernel_reals(
    setting: RewardSetting, object_size: float, finger_length: np.ndarray, w: RewardWeights = WEIGHTS
) -> np.ndarray:
    """float [22]: what the compiled reward (_step.c, its W_* layout) reads of one episode:
    the weights, the setting, the normalisers, the object's size and the hand's reach."""
    return np.array(
        [
            w.w_p, w.w_v, w.w_e, w.w_rho, w.w_c, w.w_a, w.phi_trans, w.hang_phase, w.hang_penalty,
            w.hold_drift_cap, w.pen_free, w.pen_span,
            setting.w_imitation, setting.w_adaptive, float(setting.adaptive_schedule == "ramp"),
            setting.w_hold, setting.w_pen,
            MAX_POSE_DEV, MAX_VEL_DEV, POSE_TOLERANCE_RAD, object_size, float(np.sum(finger_length)),
        ]
    )  # fmt: skip
