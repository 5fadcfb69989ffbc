"""The scripted wrist's grasp pose (docs/DESIGN.md "Wrist"), measured in the compiled scene."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mimicgrasp.core.hand import HAND_PRESETS, HandSpec
from mimicgrasp.core.objects import SHAPES, ObjectSpec
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.scene import Scene, build_scene
from mimicgrasp.core.wrist import (
    APPROACH_HEIGHT_M,
    PALM_CLEARANCE_M,
    PINCH_BELOW_SCALE,
    WRAP_RADIUS_M,
    finger_reach,
    pinched,
    wrap_centre_depth,
)

MEDIAN_BALL = ObjectSpec("sphere", 0.75)


def _at_grasp_pose(obj: ObjectSpec, hand: HandSpec | None = None) -> tuple[Scene, mujoco.MjData, float]:
    """The scene with the wrist at its grasp pose; the palm's gap above the object, m."""
    sc = build_scene(hand or HandSpec(), obj)
    d = mujoco.MjData(sc.model)
    d.qpos[sc.wrist_qpos] = [0.0, 0.0, -APPROACH_HEIGHT_M]  # the approach's end
    mujoco.mj_kinematics(sc.model, d)
    palm = mujoco.mj_name2id(sc.model, mujoco.mjtObj.mjOBJ_GEOM, "palm")
    gap = mujoco.mj_geomDistance(sc.model, d, palm, sc.object_geom, 0.5, None)
    return sc, d, gap


@pytest.mark.parametrize("hand", HAND_PRESETS)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("scale", [PINCH_BELOW_SCALE, 0.5, 0.75, 1.0, 1.2])
def test_the_object_sits_at_least_at_the_wraps_depth(hand: str, shape: str, scale: float) -> None:
    obj = ObjectSpec(shape, scale)
    spec = HAND_PRESETS[hand]
    _, _, gap = _at_grasp_pose(obj, spec)
    radius = obj.size / 2.0
    # Measured from the compiled geometry: the palm's face never closer than the clearance,
    # and the object's centre never shallower than the centre of this hand's wrap.
    depth = wrap_centre_depth(spec)
    assert gap == pytest.approx(max(PALM_CLEARANCE_M, depth - radius), abs=1e-6)
    assert radius + gap >= depth - 1e-6


def test_the_wrap_grows_with_the_fingers() -> None:
    """The standard hand's wrap is the median ball's; a hand with fingers 0.7x or 1.3x as long
    wraps a ball 0.7x or 1.3x as large, whatever the mix of segment scales."""
    assert finger_reach(HandSpec()) == 1.0
    assert wrap_centre_depth(HandSpec()) == pytest.approx(WRAP_RADIUS_M + PALM_CLEARANCE_M)
    assert finger_reach(HandSpec.from_scale(0.7)) == pytest.approx(0.7)
    assert finger_reach(HandSpec.from_scale(1.3)) == pytest.approx(1.3)
    long_gap = wrap_centre_depth(HandSpec.from_scale(1.3)) - PALM_CLEARANCE_M
    assert long_gap == pytest.approx(1.3 * WRAP_RADIUS_M)
    # Longer fingers anywhere reach further; one finger's scale moves it by its share.
    one_long = HandSpec.from_scale([1.0, 1.3, 1.0, 1.0, 1.0])
    assert 1.0 < finger_reach(one_long) < finger_reach(HandSpec.from_scale(1.3))


def test_the_median_ball_is_the_design_object() -> None:
    """The depth is the reference's own: the median ball, 3 mm under the palm."""
    _, _, gap = _at_grasp_pose(MEDIAN_BALL)
    assert gap == pytest.approx(PALM_CLEARANCE_M, abs=1e-6)
    assert MEDIAN_BALL.size / 2.0 == pytest.approx(WRAP_RADIUS_M)


def _closed_reference(obj: ObjectSpec, hand: HandSpec | None = None) -> tuple[Scene, mujoco.MjData]:
    """The scene with the wrist at its grasp pose and the hand in the reference's final
    (closed) pose, contacts found."""
    sc, d, _ = _at_grasp_pose(obj, hand)
    d.qpos[sc.dof_qpos] = load_default_reference().dof[-1]
    mujoco.mj_kinematics(sc.model, d)
    mujoco.mj_collision(sc.model, d)
    return sc, d


def _depth_into(sc: Scene, d: mujoco.MjData, geom: int) -> float:
    """m: the deepest hand contact with ``geom`` (0 when none)."""
    hand = set(sc.hand_geoms.tolist())
    depths = [
        -c.dist for c in d.contact[: d.ncon] if geom in (c.geom1, c.geom2) and {c.geom1, c.geom2} & hand
    ]
    return max(depths, default=0.0)


def test_the_median_ball_leaves_the_reference_wrap_above_the_table() -> None:
    """With the palm only a clearance above a 2-3 cm object, the reference's closed pose
    would sink 37-46 mm into the table (which is why small objects are not wrapped under the
    palm); at the median ball's depth, not at all."""
    sc, d = _closed_reference(MEDIAN_BALL)
    assert _depth_into(sc, d, sc.table_geom) == 0.0


def test_objects_below_the_band_are_pinched_and_the_rest_wrapped() -> None:
    assert all(pinched(ObjectSpec(s, x)) for s in SHAPES for x in (0.25, 0.3, 0.47, 0.474))
    assert not any(pinched(ObjectSpec(s, x)) for s in SHAPES for x in (0.475, 0.5, 1.0, 1.5))


@pytest.mark.parametrize("hand", HAND_PRESETS)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("scale", [0.25, 0.3, 0.4, 0.47])
def test_a_small_object_sits_between_the_thumb_and_index_of_the_closed_reference(
    hand: str, shape: str, scale: float
) -> None:
    """Measured in the compiled scene, for every hand: the object's centre is the midpoint of
    the thumb and index fingertips in the reference's closed pose, so the two close on it a
    little past that pose (a pinch) while the other fingers keep it; for the smallest objects
    the wrist rises a few mm, so that the closed pose stays clear of the table; and of the
    object itself up to lambda 0.4."""
    obj = ObjectSpec(shape, scale, offset=(0.006, -0.004))
    sc, d = _closed_reference(obj, HAND_PRESETS[hand])
    tips = d.site_xpos[sc.tip_site]
    rise = (tips[0] + tips[1]) / 2.0 - d.xpos[sc.object_body]
    np.testing.assert_allclose(rise[:2], 0.0, atol=1e-9)
    assert -1e-9 <= rise[2] < 0.008
    assert _depth_into(sc, d, sc.table_geom) == 0.0
    if scale <= 0.4:
        assert _depth_into(sc, d, sc.object_geom) == 0.0
