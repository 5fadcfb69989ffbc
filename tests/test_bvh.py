"""Tests of the BVH importer on files written by an independent library (bvhio).

Test skeleton (world, metres, BVH rest pose = Mixamo T-pose): the character faces +Z with Y
up; the right arm runs along -X; the right palm faces down (-Y); the four fingers point along
-X, index at +Z (front), little finger at -Z; the thumb lies in the palm plane, pointing
between distal and front, (-1, 0, 1)/sqrt(2).

Expected anatomical axes of that hand, by hand (not by the importer's formulas):

* fingers: along = -X, hinge (our X, radial) = +Z, palmar (our Z) = -Y. Flexion = a
  right-handed rotation about +Z, which swings a fingertip from -X toward -Y (into the palm);
  abduction = a rotation about -Y, positive toward the little finger (-Z).
* thumb: along = (-1, 0, 1)/sqrt(2); its pad faces the index finger, (-1, 0, -1)/sqrt(2);
  hinge = along x pad = -Y. Flexion swings the thumb in the palm plane toward the index.

Rotations are written as BVH channel values by bvhio (float32 quaternions, nine decimals).
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import bvhio
import numpy as np
import pytest
from numpy.typing import NDArray
from pyglm import glm
from SpatialTransform import Pose

from mimicgrasp.core import joints
from mimicgrasp.core.bvh import ImportedClip, load_bvh, parse_bvh_text
from mimicgrasp.core.errors import ReferenceFormatError

Vec = NDArray[np.float64]
TOL = 1e-6  # radians: float32 quaternions in the writer (observed error < 4e-7)

MIXAMO = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "little": "Pinky"}
SQ = 1.0 / math.sqrt(2.0)
# Bone 1 position relative to RightHand, and lengths of bones 1..4.
BASE = {
    "thumb": (-0.020, 0.0, 0.022),
    "index": (-0.090, 0.0, 0.025),
    "middle": (-0.095, 0.0, 0.0),
    "ring": (-0.090, 0.0, -0.016),
    "little": (-0.080, 0.0, -0.033),
}
LENGTHS = {
    "thumb": (0.035, 0.030, 0.025, 0.020),
    "index": (0.040, 0.025, 0.020, 0.018),
    "middle": (0.045, 0.028, 0.021, 0.018),
    "ring": (0.042, 0.026, 0.020, 0.017),
    "little": (0.033, 0.020, 0.017, 0.015),
}
AXES = {  # finger -> (along, hinge, palmar) in world coordinates, see module docstring
    "thumb": ((-SQ, 0.0, SQ), (0.0, -1.0, 0.0), (-SQ, 0.0, -SQ)),
    **{
        f: ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))
        for f in ("index", "middle", "ring", "little")
    },
}
DOF = {name: i for i, name in enumerate(joints.DOF_NAMES)}
JOINT_OF = {(j.finger, j.segment): j.name for j in joints.JOINTS}


def bone(finger: str, k: int) -> str:
    return f"RightHand{MIXAMO[finger]}{k}"


def rot(axis: Vec, deg: float) -> glm.quat:
    return glm.angleAxis(math.radians(deg), glm.vec3(*map(float, axis)))


def turn(q: glm.quat, v: tuple[float, float, float]) -> Vec:
    """``v`` rotated by ``q`` (with the writer's own maths), as a numpy [3] vector."""
    return np.array((q * glm.vec3(*v)).to_list(), dtype=np.float64)


@dataclass
class Rig:
    """A bvhio skeleton: a Mixamo-like body with a full right hand and a decoy left hand."""

    root: bvhio.BvhJoint
    by_name: dict[str, bvhio.BvhJoint]
    prefix: str

    def add(self, parent: str | None, name: str, offset: Vec) -> bvhio.BvhJoint:
        j = bvhio.BvhJoint(self.prefix + name, glm.vec3(*map(float, offset)))
        j.Channels = ["Zrotation", "Xrotation", "Yrotation"]
        if parent is not None:
            self.by_name[parent].Children.append(j)
        self.by_name[name] = j
        return j


def make_rig(
    prefix: str = "mixamorig:", q: Vec | None = None, tips: bool = True, index_tip: Vec | None = None
) -> Rig:
    """``q`` [3, 3] rotates the whole rest hand geometry; ``index_tip`` overrides the rest
    offset of RightHandIndex4 (or of bone 3's End Site when ``tips`` is False)."""
    q = np.eye(3) if q is None else q
    root = bvhio.BvhJoint(prefix + "Hips", glm.vec3(0.0, 1.0, 0.0))
    root.Channels = ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]
    rig = Rig(root, {"Hips": root}, prefix)
    chain = [
        ("Hips", "Spine", (0, 0.1, 0)),
        ("Spine", "Spine1", (0, 0.12, 0)),
        ("Spine1", "Spine2", (0, 0.12, 0)),
        ("Spine2", "Neck", (0, 0.15, 0)),
        ("Neck", "Head", (0, 0.1, 0)),
        ("Spine2", "LeftShoulder", (0.06, 0.1, 0)),
        ("LeftShoulder", "LeftArm", (0.12, 0, 0)),
        ("LeftArm", "LeftHand", (0.54, 0, 0)),
        ("LeftHand", "LeftHandIndex1", (0.09, 0, 0.025)),
        ("Spine2", "RightShoulder", (-0.06, 0.1, 0)),
        ("RightShoulder", "RightArm", (-0.12, 0, 0)),
        ("RightArm", "RightForeArm", (-0.28, 0, 0)),
        ("RightForeArm", "RightHand", (-0.26, 0, 0)),
    ]
    for parent, name, rest in chain:
        rig.add(parent, name, np.array(rest, dtype=np.float64))
    for finger in joints.FINGERS:
        along = q @ np.array(AXES[finger][0])
        parent = "RightHand"
        for k in (1, 2, 3, 4) if tips else (1, 2, 3):
            offset = q @ np.array(BASE[finger]) if k == 1 else along * LENGTHS[finger][k - 2]
            if finger == "index" and k == 4 and index_tip is not None:
                offset = index_tip
            rig.add(parent, bone(finger, k), offset)
            parent = bone(finger, k)
        last = rig.by_name[parent]
        last.EndSite = glm.vec3(*map(float, along * LENGTHS[finger][3 if tips else 2]))
        if finger == "index" and not tips and index_tip is not None:
            last.EndSite = glm.vec3(*map(float, index_tip))
    return rig


def set_frames(rig: Rig, frames: list[dict[str, glm.quat]]) -> None:
    """One keyframe per entry: bone name -> local rotation (identity when absent)."""
    for name, j in rig.by_name.items():
        j.Keyframes = [Pose(j.Offset, f.get(name, glm.quat())) for f in frames]


def write(rig: Rig, path: Path, frames: list[dict[str, glm.quat]], frame_time: float) -> Path:
    set_frames(rig, frames)
    bvhio.writeBvh(str(path), bvhio.BvhContainer(rig.root, len(frames), frame_time))
    return path


def finger_pose(
    finger: str, flex: tuple[float, float, float], abd: float = 0.0, q: Vec | None = None
) -> dict[str, glm.quat]:
    """Local rotations (degrees) of bones 1..3: bone 1 is Rz(abd) @ Rx(flex) in its frame,
    i.e. about the world palmar axis, then about the world hinge axis."""
    q = np.eye(3) if q is None else q
    _, hinge, palmar = (q @ np.array(a) for a in AXES[finger])
    pose = {bone(finger, 1): rot(palmar, abd) * rot(hinge, flex[0])}
    pose.update({bone(finger, k + 1): rot(hinge, flex[k]) for k in (1, 2)})
    return pose


def dof(clip: ImportedClip, finger: str, seg: int, kind: str = "flex") -> Vec:
    return clip.dof[:, DOF[f"{JOINT_OF[(finger, seg)]}_{kind}"]]


POSES = {  # finger -> ((flex of bones 1..3), abd of bone 1), degrees, inside Table 1
    "thumb": ((20.0, 30.0, 45.0), 15.0),
    "index": ((40.0, 60.0, 30.0), -10.0),
    "middle": ((55.0, 70.0, 20.0), 0.0),
    "ring": ((-3.0, 80.0, 40.0), 5.0),
    "little": ((85.0, 10.0, 44.0), 12.0),
}


def all_fingers(q: Vec | None = None) -> dict[str, glm.quat]:
    pose: dict[str, glm.quat] = {}
    for finger, (flex, abd) in POSES.items():
        pose.update(finger_pose(finger, flex, abd, q))
    return pose


def assert_pose(clip: ImportedClip, frame: int = 0) -> None:
    for finger, (flex, abd) in POSES.items():
        for seg in range(3):
            assert dof(clip, finger, seg)[frame] == pytest.approx(math.radians(flex[seg]), abs=TOL), (
                finger,
                seg,
            )
        assert dof(clip, finger, 0, "abd")[frame] == pytest.approx(math.radians(abd), abs=TOL)


def load_quietly(path: Path) -> ImportedClip:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an in-range clip must not warn
        return load_bvh(path)


@pytest.mark.parametrize("prefix", ["mixamorig:", "", "mixamorig1:"])
def test_flexion_and_abduction_of_all_fingers(tmp_path: Path, prefix: str) -> None:
    path = write(make_rig(prefix), tmp_path / "a.bvh", [all_fingers()], 1 / 30)
    clip = load_quietly(path)
    assert clip.dof.shape == (1, joints.N_DOFS) and clip.dof.dtype == np.float64
    assert clip.clamped == ()
    assert_pose(clip)


def test_flexion_curls_toward_the_palm() -> None:
    # The test's own axes: +40 deg about the finger hinge must move the tip into the palm.
    tip = turn(finger_pose("index", (40, 0, 0))[bone("index", 1)], (-1.0, 0.0, 0.0))
    assert tip[1] < -0.5  # palm faces -Y
    thumb = turn(finger_pose("thumb", (30, 0, 0))[bone("thumb", 1)], AXES["thumb"][0])
    assert np.dot(thumb, AXES["thumb"][2]) > 0.4  # toward the pad, i.e. the index


def test_abduction_sign(tmp_path: Path) -> None:
    # Spread the index toward the thumb (+Z) and the little finger away from it (-Z).
    to_thumb = rot(np.array([0.0, 1.0, 0.0]), 10.0)
    assert turn(to_thumb, (-1.0, 0.0, 0.0))[2] > 0.1
    away = rot(np.array([0.0, 1.0, 0.0]), -8.0)
    path = write(
        make_rig(), tmp_path / "a.bvh", [{bone("index", 1): to_thumb, bone("little", 1): away}], 1 / 30
    )
    clip = load_quietly(path)
    assert dof(clip, "index", 0, "abd")[0] == pytest.approx(math.radians(-10), abs=TOL)
    assert dof(clip, "little", 0, "abd")[0] == pytest.approx(math.radians(8), abs=TOL)
    assert dof(clip, "index", 0)[0] == pytest.approx(0.0, abs=TOL)


def test_rotated_rest_geometry_gives_the_same_dofs(tmp_path: Path) -> None:
    # Axes come from the OFFSETs only: turning the whole rest hand (and the rotation axes
    # with it) must not change any DoF.
    a, b = math.radians(35), math.radians(-50)
    qz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    qx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    q = qz @ qx
    path = write(make_rig(q=q), tmp_path / "a.bvh", [all_fingers(q)], 1 / 30)
    assert_pose(load_quietly(path))


def test_body_motion_does_not_leak_into_the_fingers(tmp_path: Path) -> None:
    frame = all_fingers()
    frame.update(
        {
            "Hips": rot(np.array([0.3, 1.0, 0.2]), 70.0),
            "RightForeArm": rot(np.array([0.0, 0.0, 1.0]), -45.0),
            "RightHand": rot(np.array([1.0, 0.5, 0.0]), 30.0),
            "LeftHandIndex1": rot(np.array([0.0, 0.0, 1.0]), 80.0),
        }
    )
    assert_pose(load_quietly(write(make_rig(), tmp_path / "a.bvh", [frame], 1 / 30)))


@pytest.mark.parametrize(
    "order",
    [
        ["Xrotation", "Yrotation", "Zrotation"],
        ["Yrotation", "Zrotation", "Xrotation"],
        ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"],
    ],
)
def test_other_channel_orders(tmp_path: Path, order: list[str]) -> None:
    rig = make_rig()
    for name, j in rig.by_name.items():
        if name.startswith("RightHand") or name == "RightForeArm":
            j.Channels = list(order)
    frame = all_fingers()
    frame["RightHand"] = rot(np.array([0.2, 1.0, -0.4]), 25.0)
    text = write(rig, tmp_path / "a.bvh", [frame], 1 / 30).read_text()
    assert f"CHANNELS {len(order)} {' '.join(order)}" in text
    assert_pose(load_quietly(tmp_path / "a.bvh"))


def test_multiple_frames_and_fps(tmp_path: Path) -> None:
    angles = [0.0, 15.0, 30.0, 45.0, 60.0]
    frames = [finger_pose("middle", (a, a, a / 2)) for a in angles]
    clip = load_quietly(write(make_rig(), tmp_path / "a.bvh", frames, 1 / 24))
    assert clip.fps == pytest.approx(24.0, rel=1e-9)
    assert clip.dof.shape == (5, joints.N_DOFS)
    np.testing.assert_allclose(dof(clip, "middle", 1), np.radians(angles), atol=TOL)
    np.testing.assert_allclose(dof(clip, "middle", 2), np.radians(angles) / 2, atol=TOL)
    np.testing.assert_allclose(
        np.delete(clip.dof, [DOF["middle_mcp_flex"], DOF["middle_pip_flex"], DOF["middle_dip_flex"]], axis=1),
        0.0,
        atol=TOL,
    )


def test_clamping_warns_once_and_lists_the_dofs(tmp_path: Path) -> None:
    frames = [finger_pose("index", (100.0, 30.0, 10.0)), finger_pose("little", (0, 0, 0), 30.0)]
    path = write(make_rig(), tmp_path / "a.bvh", frames, 1 / 30)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        clip = load_bvh(path)
    assert len(caught) == 1 and issubclass(caught[0].category, UserWarning)
    message = str(caught[0].message)
    assert "index_mcp_flex" in message and "little_mcp_abd" in message
    assert re.search(r"index_mcp_flex \(by up to 10\.0 deg\)", message)
    assert set(clip.clamped) == {"index_mcp_flex", "little_mcp_abd"}
    assert dof(clip, "index", 0)[0] == pytest.approx(math.radians(90.0))
    assert dof(clip, "index", 1)[0] == pytest.approx(math.radians(30.0), abs=TOL)
    assert dof(clip, "little", 0, "abd")[1] == pytest.approx(math.radians(20.0))
    with pytest.warns(UserWarning, match="little_mcp_abd"):
        load_bvh(path)


def test_distal_direction_from_tip_bone_or_end_site(tmp_path: Path) -> None:
    # The index's distal bone bends 25 deg toward the thumb at rest; its hinge is then not
    # the middle bone's, and only the tip (bone 4 or End Site) tells.
    s = math.radians(25)
    along = np.array([-math.cos(s), 0.0, math.sin(s)])
    hinge = np.array([math.sin(s), 0.0, math.cos(s)])  # in the palm plane, normal to along
    frame = {bone("index", 3): rot(hinge, 30.0)}
    for tips in (True, False):
        rig = make_rig(tips=tips, index_tip=along * 0.018)
        clip = load_quietly(write(rig, tmp_path / "a.bvh", [frame], 1 / 30))
        assert dof(clip, "index", 2)[0] == pytest.approx(math.radians(30), abs=TOL), tips


def test_without_tip_bones_uses_bone_2_direction(tmp_path: Path) -> None:
    rig = make_rig(tips=False)
    for finger in joints.FINGERS:
        rig.by_name[bone(finger, 3)].EndSite = glm.vec3(0.0)  # no direction information
    assert_pose(load_quietly(write(rig, tmp_path / "a.bvh", [all_fingers()], 1 / 30)))


def test_bones_between_hand_and_finger_count_toward_bone_1(tmp_path: Path) -> None:
    # Some rigs put a metacarpal joint between the hand and bone 1; its rotation is part of
    # the finger's motion relative to the palm.
    rig = make_rig()
    hand, index1 = rig.by_name["RightHand"], rig.by_name["RightHandIndex1"]
    meta = bvhio.BvhJoint("mixamorig:RightInHandIndex", glm.vec3(-0.04, 0.0, 0.01))
    meta.Channels = ["Zrotation", "Xrotation", "Yrotation"]
    hand.Children[hand.Children.index(index1)] = meta
    meta.Children.append(index1)
    index1.Offset = index1.Offset - meta.Offset
    rig.by_name["RightInHandIndex"] = meta
    hinge = np.array(AXES["index"][1])
    frame = {"RightInHandIndex": rot(hinge, 10.0), bone("index", 1): rot(hinge, 30.0)}
    clip = load_quietly(write(rig, tmp_path / "a.bvh", [frame], 1 / 30))
    assert dof(clip, "index", 0)[0] == pytest.approx(math.radians(40.0), abs=TOL)


def test_text_input_crlf_tabs_and_pathlike(tmp_path: Path) -> None:
    path = write(make_rig(), tmp_path / "a.bvh", [all_fingers()], 1 / 30)
    text = path.read_text().replace("  ", "\t").replace("\n", "\r\n")
    assert_pose(parse_bvh_text(text))
    assert_pose(load_bvh("\ufeff" + text, is_text=True))  # with a byte-order mark
    assert_pose(load_bvh(str(path)))
    # Channel names are matched case-insensitively ("Zposition" is often spelt "ZPosition").
    assert_pose(parse_bvh_text(text.replace("Zposition", "ZPosition")))


@pytest.fixture
def valid_text(tmp_path: Path) -> str:
    return write(make_rig(), tmp_path / "a.bvh", [all_fingers(), {}], 1 / 30).read_text()


def expect_error(text: str, *fragments: str) -> None:
    with pytest.raises(ReferenceFormatError) as info:
        parse_bvh_text(text)
    for fragment in fragments:
        assert fragment in str(info.value)


def test_missing_bones_are_all_listed(valid_text: str) -> None:
    text = re.sub(r"mixamorig:(RightHandThumb2|RightHandPinky3)\b", r"mixamorig:X\1", valid_text)
    expect_error(text, "lacks right-hand bones: RightHandThumb2, RightHandPinky3", "mixamorig:")
    expect_error(
        valid_text.replace("mixamorig:RightHand\n", "mixamorig:Wrist\n"), "lacks right-hand bones: RightHand "
    )


def test_truncated_motion(valid_text: str) -> None:
    lines = valid_text.rstrip("\n").split("\n")
    expect_error("\n".join(lines[:-1]), "Frames: 2 but 1 line(s) of motion values")
    expect_error("\n".join([*lines, lines[-1]]), "Frames: 2 but 3 line(s)")
    lines[-1] = " ".join(lines[-1].split()[:-1])
    expect_error("\n".join(lines), "motion values", "channels")


def test_bad_values(valid_text: str) -> None:
    head, last = valid_text.rstrip("\n").rsplit("\n", 1)
    values = last.split()
    for bad, fragment in (("abc", "'abc' is not a number"), ("nan", "finite")):
        expect_error(head + "\n" + " ".join([*values[:5], bad, *values[6:]]), fragment)
    expect_error(valid_text.replace("OFFSET", "OFFSTE", 3), "unexpected keyword 'OFFSTE'")
    expect_error(valid_text.replace("Frames: 2", "Frames: 0"), "0 frames")
    expect_error(re.sub(r"Frame Time: \S+", "Frame Time: 0", valid_text), "Frame Time")
    expect_error(
        valid_text.replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation", 1), "unknown channel 'Wrotation'"
    )


def test_missing_sections(valid_text: str) -> None:
    expect_error(valid_text.split("MOTION")[0], "missing MOTION")
    expect_error("", "empty")
    expect_error(" \r\n\t\n", "empty")
    expect_error(valid_text.replace("HIERARCHY", "HIERARCH"), "expected 'HIERARCHY'")
    lines = valid_text.split("MOTION")[0].split("\n")
    expect_error(
        "\n".join(lines[: len(lines) // 2]) + "\nMOTION\nFrames: 1\nFrame Time: 0.1\n0\n", "ends early"
    )


def test_bvh_clip_becomes_a_reference_that_the_env_runs(tmp_path: Path) -> None:
    """A Mixamo BVH clip drives a full episode: resampled to the control rate, replayed."""
    from mimicgrasp.core.baselines import ReplayPolicy
    from mimicgrasp.core.objects import ObjectSpec
    from mimicgrasp.core.reference import load_bvh_reference
    from mimicgrasp.core.rollout import rollout

    angles = np.linspace(0.0, 60.0, 49)  # 2 s at 24 fps
    frames = [finger_pose("index", (a, a, a / 2)) for a in angles]
    ref = load_bvh_reference(write(make_rig(), tmp_path / "grab.bvh", frames, 1 / 24))
    assert ref.name == "grab"
    assert ref.n_steps == 100  # 2 s at the 50 Hz control rate
    np.testing.assert_allclose(ref.dof[-1, DOF["index_pip_flex"]], math.radians(60.0), atol=1e-5)
    res = rollout(ReplayPolicy(ref), ObjectSpec("sphere", 0.75, solid=False), reference=ref)
    assert res.metrics.sim == 1.0
