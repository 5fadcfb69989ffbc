"""Left hands (docs/API.md "Left hands"): a left hand's grasp is the mirror image, through the
world's x = 0 plane, of the right hand's grasp of the mirrored object. One model, the right
hand, is simulated; the result is reflected exactly (x -> -x, rotations R -> S R S with
S = diag(-1, 1, 1)). Every metric is a distance, a height or a contact fraction, all the
same in the mirror.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

import numpy as np

from .hand import HandSpec
from .objects import ObjectSpec
from .rollout import Policy, RolloutResult, Trajectory, rollout

Side = Literal["right", "left"]
_FLIP_X = np.array([-1.0, 1.0, 1.0])
FLIP_WXYZ = np.array([1.0, 1.0, -1.0, -1.0])  # (w, x, y, z) of R -> of S R S


def mirror_object(obj: ObjectSpec) -> ObjectSpec:
    """The object reflected through x = 0 (its own inverse): its offset's x and its yaw change sign, and its
    orientation R becomes S R S, (x, y, z, w) -> (x, -y, -z, w). Every primitive is its own
    mirror image in its own frame, so S R S of the shape is the reflected object exactly; a
    mesh is not, so its hulls are reflected in its own frame too (``mirrored``)."""
    q = obj.orientation
    turned = None if q is None else (q[0], -q[1], -q[2], q[3])
    flip = not obj.mirrored if obj.mesh is not None else obj.mirrored
    return replace(
        obj, offset=(-obj.offset[0], obj.offset[1]), yaw=-obj.yaw, orientation=turned, mirrored=flip
    )


def mirror_trajectory(traj: Trajectory) -> Trajectory:
    """World positions x -> -x, the object's rotation R -> S R S. Joint angles, contacts,
    distances and reward terms are the same in the mirror (the observation, hand-frame, too)."""
    return replace(
        traj,
        palm_pos=traj.palm_pos * _FLIP_X,
        object_pos=traj.object_pos * _FLIP_X,
        object_quat=traj.object_quat * FLIP_WXYZ,
    )


def rollout_side(
    policy: Policy, obj: ObjectSpec, hand: HandSpec, side: Side = "right", **kwargs: object
) -> RolloutResult:
    """``rollout`` for either hand. A left hand simulates the right one on
    ``mirror_object(obj)`` and mirrors the trajectory; the result's ``obj`` is the object
    that was simulated (the right hand's), its trajectory the left hand's."""
    if side == "right":
        return rollout(policy, obj, hand, **kwargs)  # type: ignore[arg-type]
    res = rollout(policy, mirror_object(obj), hand, **kwargs)  # type: ignore[arg-type]
    return replace(res, trajectory=mirror_trajectory(res.trajectory))
