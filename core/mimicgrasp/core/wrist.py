"""The scripted wrist (not the policy's): approach from above, hold during the grasp, lift,
hold in the air. It adapts to the object's size and position (docs/DESIGN.md "Wrist").

The wrist is a mount body with three world-aligned slide joints driven by stiff position
servos. From above (today's approach, kept bit for bit) the palm hangs under it, palm down
(hand Z, palmar, = world -Z; hand Y, distal, = world +Y; hand X, radial, = world -X: a right
hand seen from above has its thumb on -X).
Other approaches (from the side, turned about the vertical) are approach.py's: the mount
turned, its slides still world-aligned (docs/DESIGN.md "Approaches").
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from .hand import PALM_HALF, HandSpec, add_hand, to_hand_frame
from .joints import DOF_NAMES, FINGERS
from .objects import ObjectSpec
from .reference import Timeline, load_default_reference, min_jerk

# Rotation of 180 degrees about Y: (w, x, y, z).
PALM_DOWN_QUAT = (0.0, 0.0, 1.0, 0.0)
# Slide axes in the mount's (palm-down) frame, chosen so that each equals a world axis.
WRIST_AXES: dict[str, tuple[float, float, float]] = {
    "x": (-1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0),
    "z": (0.0, 0.0, -1.0),
}
WRIST_KP = 4000.0  # N/m: a 0.3 kg load sags 0.7 mm
WRIST_DAMPRATIO = 1.0

APPROACH_HEIGHT_M = 0.10  # the wrist starts this far above its grasp pose
LIFT_HEIGHT_M = 0.10  # and lifts the object this far
PALM_CLEARANCE_M = 0.003  # gap between palm and object top at the grasp pose
# Where the object's centre sits under the palm, hand frame: across, between the middle
# and index roots; along, the MCP line just past the centre (0.1 radii), so the fingers wrap the
# far side and small objects sit under the finger roots where the fingertips reach them.
GRASP_X_M = 0.004
MCP_LINE_Y_M = 0.085
GRASP_BACKOFF_RADII = 0.1
# Radius of the median ball (7.5 cm, objects.py) that the reference's wrap was designed
# around, with the standard hand's fingers; the wrap grows with their length (DESIGN.md
# "Wrist"). The object's centre sits at least this far below the palm's face, plus the gap.
WRAP_RADIUS_M = 0.0375
# Objects below this size factor are pinched instead of wrapped: their centre sits at the
# pinch point (below), between the thumb and index fingertips of the reference's closed pose,
# where those two close on it within a few hundredths of a rad^2 of that pose (DESIGN.md
# "Wrist"). The lower edge of the size-band teacher's core band (trainer teachers) is the same.
PINCH_BELOW_SCALE = 0.475


def _total_finger_length(hand: HandSpec) -> float:
    return sum(hand.finger_length(f) for f in FINGERS)


_STANDARD_FINGER_LENGTH = _total_finger_length(HandSpec())


def finger_reach(hand: HandSpec) -> float:
    """The hand's total finger length over the standard hand's (1 for an unscaled hand)."""
    return _total_finger_length(hand) / _STANDARD_FINGER_LENGTH


def wrap_centre_depth(hand: HandSpec) -> float:
    """m: the least depth of the object's centre below the palm's face at the grasp pose."""
    return WRAP_RADIUS_M * finger_reach(hand) + PALM_CLEARANCE_M


@functools.lru_cache(maxsize=64)
def pinch_point(hand: HandSpec) -> tuple[float, float, float, float]:
    """Hand frame, m: the midpoint (x, y, z) of the thumb and index fingertip centres in the
    default reference's final (closed) pose on this hand, and the hand Z (palmar) of the
    lowest fingertip surface in that pose; by forward kinematics of the hand alone."""
    spec = mujoco.MjSpec()
    add_hand(spec.worldbody, hand)
    model = spec.compile()
    data = mujoco.MjData(model)
    for name, angle in zip(DOF_NAMES, load_default_reference().dof[-1], strict=True):
        data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]] = angle
    mujoco.mj_kinematics(model, data)
    sites = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{f}_tip") for f in FINGERS]
    palm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "palm")
    tips = to_hand_frame(data, palm, data.site_xpos[sites])
    lowest = max(tips[i, 2] + hand.tip_radius(f) for i, f in enumerate(FINGERS))
    x, y, z = (tips[FINGERS.index("thumb")] + tips[FINGERS.index("index")]) / 2.0
    return float(x), float(y), float(z), float(lowest)


def pinched(obj: ObjectSpec) -> bool:
    """Whether the wrist places ``obj`` for a pinch (at the pinch point) instead of a wrap."""
    return obj.size_factor < PINCH_BELOW_SCALE


def grasp_centre(obj: ObjectSpec, hand: HandSpec) -> tuple[float, float, float]:
    """Where the object's centre sits at the grasp pose, m: hand X and Y of the palm origin,
    and depth below the palm's face (hand Z less the palm's half thickness)."""
    if pinched(obj):
        # At the pinch point, unless the closed pose's lowest fingertip would then be lower
        # than the table's clearance: the wrist then rises, the object a little under it.
        px, py, pz, lowest = pinch_point(hand)
        return px, py, max(pz, lowest + PALM_CLEARANCE_M - obj.half_height) - PALM_HALF[2]
    # The palm clears the object's top; the backoff is by half its characteristic size
    # (docs/DESIGN.md "Object model"). For the paper's forms both are its radius.
    radius = obj.size / 2.0
    depth = max(obj.half_height + PALM_CLEARANCE_M, wrap_centre_depth(hand))
    return GRASP_X_M, MCP_LINE_Y_M - GRASP_BACKOFF_RADII * radius, depth


def wrist_grasp_pos(obj: ObjectSpec, hand: HandSpec) -> np.ndarray:
    """float64 [3], world m: the palm origin (wrist centre) at the grasp pose."""
    x_hand, y_hand, depth = grasp_centre(obj, hand)
    # hand X = world -X, hand Y = world +Y (see module doc); the object rests on the table.
    x, y = obj.offset
    return np.array([x + x_hand, y - y_hand, obj.half_height + depth + PALM_HALF[2]])


def wrist_start(obj: ObjectSpec, hand: HandSpec) -> np.ndarray:
    """float64 [3], world m: the wrist at phase 0."""
    return wrist_grasp_pos(obj, hand) + np.array([0.0, 0.0, APPROACH_HEIGHT_M])


def wrist_offset(phase: float, timeline: Timeline) -> np.ndarray:
    """float64 [3], m: slide-joint targets (displacement from ``wrist_start``) at ``phase``."""
    down = min_jerk(phase / timeline.approach_end) * APPROACH_HEIGHT_M
    lift_span = timeline.lift_end - timeline.lift_start
    up = min_jerk((phase - timeline.lift_start) / lift_span) * LIFT_HEIGHT_M
    return np.array([0.0, 0.0, up - down])


def wrist_offset_along(
    phase: float, timeline: Timeline, direction: tuple[float, ...], distance: float
) -> np.ndarray:
    """float64 [3], world m: the slide targets of an approach along the unit ``direction``
    (world, start to grasp) over ``distance``, then the lift up (docs/DESIGN.md "Approaches")."""
    down = min_jerk(phase / timeline.approach_end) * distance
    lift_span = timeline.lift_end - timeline.lift_start
    up = min_jerk((phase - timeline.lift_start) / lift_span) * LIFT_HEIGHT_M
    return np.array(direction) * down + np.array([0.0, 0.0, up])


@functools.lru_cache(maxsize=64)
def wrist_offsets(
    timeline: Timeline,
    n_steps: int,
    direction: tuple[float, ...] | None = None,
    distance: float = APPROACH_HEIGHT_M,
) -> np.ndarray:
    """float64 [n_steps + 1, 3], read-only: the slide targets at every control step's phase;
    ``direction`` None: today's approach from above (``wrist_offset``), else
    ``wrist_offset_along`` (the slides are world-aligned either way)."""
    if direction is None:
        out = np.array([wrist_offset(k / n_steps, timeline) for k in range(n_steps + 1)])
    else:
        out = np.array(
            [wrist_offset_along(k / n_steps, timeline, direction, distance) for k in range(n_steps + 1)]
        )
    out.setflags(write=False)
    return out
