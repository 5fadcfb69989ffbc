"""The compiled MuJoCo model matches the one joint table, for every hand and object."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from mimicgrasp.core import joints
from mimicgrasp.core.hand import PALM_MASS_KG, SEGMENT_MASS_KG
from mimicgrasp.core.objects import DENSITY_KG_M3, ObjectSpec
from mimicgrasp.core.scene import build_scene

from .conftest import hand_of


def test_table_counts_match_the_paper() -> None:
    # The counts everything sizes itself by are the table's own: 3 joints a finger (15), and
    # the DoFs they carry (20, the paper's action length).
    assert joints.N_JOINTS == len(joints.JOINTS) == 3 * len(joints.FINGERS)
    assert joints.N_DOFS == sum(len(j.dofs) for j in joints.JOINTS) == len(set(joints.DOF_NAMES))
    # Table 1: each finger has 2 DoFs at its proximal joint, 1 at the middle and distal.
    for finger in joints.FINGERS:
        counts = [len(j.dofs) for j in joints.JOINTS if j.finger == finger]
        assert counts == [2, 1, 1]


@pytest.mark.parametrize(
    ("name", "lo", "hi"),
    [
        ("index_mcp_flex", -5, 90),
        ("index_mcp_abd", -20, 20),
        ("ring_pip_flex", 0, 90),
        ("little_dip_flex", 0, 45),
        ("thumb_cmc_flex", -60, 30),
        ("thumb_cmc_abd", -50, 50),
        ("thumb_mcp_flex", 0, 90),
        ("thumb_ip_flex", 0, 90),
    ],
)
def test_table1_limits(name: str, lo: float, hi: float) -> None:
    dof = joints.DOFS[joints.DOF_NAMES.index(name)]
    assert (dof.lower_deg, dof.upper_deg) == (lo, hi)
    assert dof.lower_deg <= dof.rest_deg <= dof.upper_deg


def test_compiled_model_matches_table(cell: tuple[str, float, str]) -> None:
    shape, scale, hand = cell
    sc = build_scene(hand_of(hand), ObjectSpec(shape, scale))
    m = sc.model
    hinge_names = [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert tuple(hinge_names) == joints.DOF_NAMES
    for i, dof in enumerate(joints.DOFS):
        j = m.joint(dof.name)
        assert np.allclose(j.range, [dof.lower, dof.upper])
        assert m.jnt_limited[j.id] == 1
        axis = [1, 0, 0] if dof.axis == "x" else [0, 0, 1]
        assert np.allclose(m.jnt_axis[j.id], axis)
        act = m.actuator(dof.name)
        assert act.trnid[0] == j.id
        assert np.allclose(m.actuator_actrange[act.id], [dof.lower, dof.upper])
        assert sc.dof_qpos[i] == m.jnt_qposadr[j.id]
    assert m.nu == joints.N_DOFS + 3  # 20 finger servos + the scripted wrist's three
    # Masses: 0.5 kg palm, 0.03 kg per finger segment (paper section 3).
    assert math.isclose(m.body("palm").mass[0], PALM_MASS_KG)
    for jn in joints.JOINT_NAMES:
        assert math.isclose(m.body(jn).mass[0], SEGMENT_MASS_KG, rel_tol=1e-9)
    # Every segment carries a collider, every fingertip a sphere.
    for jn in joints.JOINT_NAMES:
        assert any(m.geom_bodyid[g] == m.body(jn).id for g in range(m.ngeom))
    for g in sc.tip_geom:
        assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
    obj = ObjectSpec(shape, scale)
    volume = {
        "sphere": math.pi / 6 * obj.size**3,
        "cube": obj.size**3,
        "cylinder": math.pi * (obj.size / 2) ** 2 * obj.geom_size[1] * 2,
    }[shape]
    assert math.isclose(m.body("object").mass[0], DENSITY_KG_M3 * volume, rel_tol=1e-6)


def test_finger_scale_changes_segment_lengths() -> None:
    base = build_scene(hand_of("normal"), ObjectSpec()).model
    long = build_scene(hand_of("long"), ObjectSpec()).model
    for jn in ("index_pip", "thumb_ip", "little_dip"):
        assert math.isclose(long.body(jn).pos[1], 1.3 * base.body(jn).pos[1], rel_tol=1e-9)


def test_scene_is_cached_and_shared() -> None:
    a = build_scene(hand_of("normal"), ObjectSpec("cube", 0.5))
    b = build_scene(hand_of("normal"), ObjectSpec("cube", 0.5))
    assert a is b and a.model is b.model
