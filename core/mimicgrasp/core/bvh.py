"""BVH importer for Mixamo-named right-hand clips.

Reads the HIERARCHY and MOTION sections of a BVH file (any extra joints, e.g. a whole
Mixamo body, are allowed), finds the right-hand bones by their Mixamo names (with or
without a ``mixamorig:``-style prefix) and turns the finger rotations into the 20 DoFs of
``joints.DOF_NAMES``.

Conventions. A BVH rest pose has no rotations: every joint frame is world-aligned at rest,
and a joint's local rotation is the product of its rotation channels in the listed order
(``Zrotation Xrotation Yrotation`` gives ``Rz @ Rx @ Ry``), in degrees. Anatomical axes are
therefore derived from the rest geometry (the OFFSETs):

* hand: distal ``Y_h`` = RightHand -> RightHandMiddle1, radial ``R`` = RightHandPinky1 ->
  RightHandIndex1 made orthogonal to ``Y_h``, palmar ``P = R x Y_h``;
* bone ``b``: ``Y`` = unit vector to its child bone (bone 3: to bone 4 or its End Site, else
  bone 2's direction), hinge ``X = unit(Y x P_b)``, ``Z = X x Y`` (palmar), where ``P_b`` is
  the hand's ``P`` for the four fingers and, for the thumb, the direction from the thumb
  toward RightHandIndex1 orthogonal to the thumb's first bone (the pad faces the index);
* the bone's rotation relative to its anatomical parent (RightHand for bone 1), expressed
  in that frame, is decomposed as ``Rz(abd) @ Rx(flex) @ Ry(twist)``; twist is dropped and
  abduction is kept for bone 1 only. The BVH rest pose is our zero pose.

Positive flexion curls toward ``P``; positive abduction turns toward the little finger.
"""

from __future__ import annotations

import itertools
import math
import os
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mimicgrasp.core import joints
from mimicgrasp.core.errors import ReferenceFormatError

FloatArray = NDArray[np.float64]

_HAND = "RightHand"
_MIXAMO_FINGER: dict[str, str] = {
    "thumb": "Thumb",
    "index": "Index",
    "middle": "Middle",
    "ring": "Ring",
    "little": "Pinky",
}
_CHANNEL_NAMES: dict[str, str] = {c.lower(): c for a in "XYZ" for c in (f"{a}position", f"{a}rotation")}
# Deviations below this (radians) are float noise of the writer (e.g. a straight PIP read as
# -1e-9 rad against its 0 limit): they are clamped silently instead of warned about.
# Relative length under which a rest-pose vector is treated as zero (degenerate skeleton).
_DEGENERATE = 1e-9
# Sine of the angle under which a bone counts as parallel to its palmar direction: its
# hinge axis would then be numerical noise.
_PARALLEL = 1e-6


def _bone(finger: str, k: int) -> str:
    """Mixamo name of bone ``k`` (1..4) of one of ``joints.FINGERS``."""
    return f"{_HAND}{_MIXAMO_FINGER[finger]}{k}"


REQUIRED_BONES: tuple[str, ...] = (_HAND, *(_bone(f, k) for f in joints.FINGERS for k in (1, 2, 3)))


@dataclass(frozen=True)
class ImportedClip:
    """A right-hand clip in our DoF space."""

    fps: float
    """Frames per second of the BVH (1 / Frame Time)."""
    dof: FloatArray
    """float64 [n_frames, 20], radians, columns in ``joints.DOF_NAMES`` order, clamped to
    the Table 1 limits."""
    clamped: tuple[str, ...]
    """Names of the DoFs that had to be clamped (a warning was already emitted)."""


@dataclass
class _Joint:
    """One HIERARCHY joint; offsets are [3] vectors in the file's length unit."""

    name: str  # with any "prefix:" stripped
    raw_name: str
    parent: int  # index of the parent joint, -1 for the root
    line: int
    offset: FloatArray | None = None
    channels: tuple[str, ...] = ()
    end_site: FloatArray | None = None
    first_column: int = 0  # column of the first channel in a motion row


def _fail(message: str) -> ReferenceFormatError:
    return ReferenceFormatError(f"malformed BVH: {message}")


class _Tokens:
    """Whitespace tokens of the hierarchy section, each with its 1-based line number."""

    def __init__(self, lines: list[str]) -> None:
        self._items = [(t, n) for n, text in enumerate(lines, 1) for t in text.split()]
        self._pos = 0

    def at_end(self) -> bool:
        return self._pos >= len(self._items)

    def take(self, expected: str) -> tuple[str, int]:
        if self.at_end():
            raise _fail(f"the HIERARCHY section ends early; expected {expected}")
        item = self._items[self._pos]
        self._pos += 1
        return item

    def expect(self, word: str) -> int:
        """Consume ``word`` and return its line number."""
        token, line = self.take(f"'{word}'")
        if token != word:
            raise _fail(f"line {line}: expected '{word}', found '{token}'")
        return line

    def number(self, what: str) -> float:
        token, line = self.take(what)
        try:
            value = float(token)
        except ValueError:
            raise _fail(f"line {line}: {what} must be a number, found '{token}'") from None
        if not math.isfinite(value):
            raise _fail(f"line {line}: {what} must be finite, found '{token}'")
        return value

    def name(self, line: int) -> str:
        """The rest of ``line`` up to an optional '{' (names may contain spaces)."""
        parts: list[str] = []
        while not self.at_end() and self._items[self._pos][1] == line:
            if self._items[self._pos][0] == "{":
                break
            parts.append(self._items[self._pos][0])
            self._pos += 1
        if not parts:
            raise _fail(f"line {line}: joint without a name")
        return " ".join(parts)


def _offset(tokens: _Tokens, owner: str) -> FloatArray:
    return np.array([tokens.number(f"OFFSET {a} of {owner}") for a in "XYZ"], dtype=np.float64)


def _channels(tokens: _Tokens, owner: str) -> tuple[str, ...]:
    count = tokens.number(f"the CHANNELS count of {owner}")
    if count < 0 or count != int(count):
        raise _fail(f"{owner}: CHANNELS count must be a non-negative integer, got {count:g}")
    names: list[str] = []
    for _ in range(int(count)):
        token, line = tokens.take(f"a channel name of {owner}")
        canonical = _CHANNEL_NAMES.get(token.lower())
        if canonical is None:
            raise _fail(f"line {line}: unknown channel '{token}' in {owner}")
        if canonical in names:
            raise _fail(f"line {line}: channel '{token}' repeated in {owner}")
        names.append(canonical)
    return tuple(names)


def _open_joint(tokens: _Tokens, line: int, parent: int) -> _Joint:
    raw = tokens.name(line)
    tokens.expect("{")
    return _Joint(name=raw.rsplit(":", 1)[-1], raw_name=raw, parent=parent, line=line)


def _end_site(tokens: _Tokens, owner: _Joint) -> None:
    tokens.expect("Site")
    tokens.expect("{")
    tokens.expect("OFFSET")
    owner.end_site = _offset(tokens, f"the End Site of {owner.raw_name}")
    tokens.expect("}")


def _parse_hierarchy(lines: list[str]) -> list[_Joint]:
    """Joints in file (depth-first) order; iterative so deep nesting cannot overflow."""
    tokens = _Tokens(lines)
    tokens.expect("HIERARCHY")
    line = tokens.expect("ROOT")
    found: list[_Joint] = [_open_joint(tokens, line, -1)]
    stack = [0]
    while stack:
        here = found[stack[-1]]
        word, line = tokens.take(f"'}}' closing joint {here.raw_name}")
        if word == "OFFSET":
            here.offset = _offset(tokens, here.raw_name)
        elif word == "CHANNELS":
            here.channels = _channels(tokens, here.raw_name)
        elif word == "JOINT":
            found.append(_open_joint(tokens, line, stack[-1]))
            stack.append(len(found) - 1)
        elif word == "End":
            _end_site(tokens, here)
        elif word == "}":
            if here.offset is None:
                raise _fail(f"joint {here.raw_name} (line {here.line}) has no OFFSET")
            stack.pop()
        else:
            raise _fail(f"line {line}: unexpected keyword '{word}' in joint {here.raw_name}")
    if not tokens.at_end():
        word, line = tokens.take("nothing")
        raise _fail(f"line {line}: unexpected '{word}' after the hierarchy (one ROOT only)")
    return found


def _header_value(entries: list[tuple[int, str]], i: int, pattern: str, label: str) -> str:
    if i >= len(entries):
        raise _fail(f"the MOTION section lacks the '{label}' line")
    line, text = entries[i]
    match = re.fullmatch(pattern, text)
    if match is None:
        raise _fail(f"line {line}: expected '{label} <value>', found '{text}'")
    return match.group(1)


def _parse_motion(lines: list[str], start: int, n_channels: int) -> tuple[float, FloatArray]:
    """Frame time (s) and the motion values [n_frames, n_channels] after the MOTION line."""
    entries = [(n, t.strip()) for n, t in enumerate(lines[start:], start + 1) if t.strip()]
    frames_text = _header_value(entries, 0, r"Frames:\s*(\S+)", "Frames:")
    time_text = _header_value(entries, 1, r"Frame\s+Time:\s*(\S+)", "Frame Time:")
    try:
        n_frames, frame_time = int(frames_text), float(time_text)
    except ValueError:
        raise _fail(f"bad frame count '{frames_text}' or frame time '{time_text}'") from None
    if n_frames <= 0:
        raise _fail(f"the clip has {n_frames} frames; at least one is needed")
    if not (math.isfinite(frame_time) and frame_time > 0.0):
        raise _fail(f"Frame Time must be a positive number of seconds, got {time_text}")
    rows = entries[2:]
    if len(rows) != n_frames:
        raise _fail(f"the header says Frames: {n_frames} but {len(rows)} line(s) of motion values follow")
    motion = np.empty((n_frames, n_channels), dtype=np.float64)
    for k, (line, text) in enumerate(rows):
        motion[k] = _motion_row(line, text, n_channels)
    return frame_time, motion


def _motion_row(line: int, text: str, n_channels: int) -> FloatArray:
    values = text.split()
    if len(values) != n_channels:
        raise _fail(f"line {line}: {len(values)} motion values, the hierarchy has {n_channels} channels")
    row = np.empty(n_channels, dtype=np.float64)
    for k, value in enumerate(values):
        try:
            row[k] = float(value)
        except ValueError:
            raise _fail(f"line {line}: motion value '{value}' is not a number") from None
    if not np.all(np.isfinite(row)):
        raise _fail(f"line {line}: motion values must be finite (found nan or inf)")
    return row


def _bone_index(skeleton: list[_Joint]) -> dict[str, int]:
    """Stripped name -> joint index for the hand bones; other names may repeat freely."""
    wanted = set(REQUIRED_BONES) | {_bone(f, 4) for f in joints.FINGERS}
    index: dict[str, int] = {}
    for i, j in enumerate(skeleton):
        if j.name in wanted:
            if j.name in index:
                raise ReferenceFormatError(
                    f"BVH clip has bone {j.name} twice (lines {skeleton[index[j.name]].line} and {j.line})"
                )
            index[j.name] = i
    missing = [b for b in REQUIRED_BONES if b not in index]
    if missing:
        raise ReferenceFormatError(
            f"BVH clip lacks right-hand bones: {', '.join(missing)} (expected Mixamo names, "
            "with or without the 'mixamorig:' prefix)"
        )
    return index


def _rest_positions(skeleton: list[_Joint]) -> FloatArray:
    """[n_joints, 3] rest positions (file length unit); parents precede children."""
    pos = np.zeros((len(skeleton), 3), dtype=np.float64)
    for i, j in enumerate(skeleton):
        offset = j.offset if j.offset is not None else np.zeros(3)
        pos[i] = offset + (pos[j.parent] if j.parent >= 0 else 0.0)
    return pos


def _unit(v: FloatArray, tol: float, what: str) -> FloatArray:
    """``v`` [3] normalised; an error naming ``what`` if its length is at most ``tol``."""
    norm = float(np.linalg.norm(v))
    if norm <= tol:
        raise ReferenceFormatError(f"BVH rest pose is degenerate: {what} has zero length")
    return v / norm


def _rotation(axis: str, degrees: FloatArray) -> FloatArray:
    """[n, 3, 3] rotations about a world axis ('X', 'Y' or 'Z') by ``degrees`` [n]."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    i, j = {"X": (1, 2), "Y": (2, 0), "Z": (0, 1)}[axis]
    m = np.tile(np.eye(3), (degrees.shape[0], 1, 1))
    m[:, i, i], m[:, i, j], m[:, j, i], m[:, j, j] = c, -s, s, c
    return m


def _local_rotation(j: _Joint, motion: FloatArray) -> FloatArray:
    """[n_frames, 3, 3] rotation of ``j`` relative to its parent, channels in listed order."""
    out = np.broadcast_to(np.eye(3), (motion.shape[0], 3, 3)).copy()
    for k, channel in enumerate(j.channels):
        if channel.endswith("rotation"):
            out = out @ _rotation(channel[0], motion[:, j.first_column + k])
    return out


def _relative_rotation(skeleton: list[_Joint], motion: FloatArray, ancestor: int, bone: int) -> FloatArray:
    """[n_frames, 3, 3] rotation of ``bone`` relative to ``ancestor`` (intermediate joints
    included, so rigs with extra bones between the hand and a finger still work)."""
    path: list[int] = []
    i = bone
    while i != ancestor:
        if i < 0:
            raise ReferenceFormatError(
                f"BVH bone {skeleton[bone].name} is not attached below {skeleton[ancestor].name}"
            )
        path.append(i)
        i = skeleton[i].parent
    out = np.broadcast_to(np.eye(3), (motion.shape[0], 3, 3)).copy()
    for i in reversed(path):
        out = out @ _local_rotation(skeleton[i], motion)
    return out


def _tip_direction(
    skeleton: list[_Joint], bones: dict[str, int], pos: FloatArray, finger: str, scale: float
) -> FloatArray | None:
    """Rest direction [3] of bone 3 from bone 4 or the End Site; None if neither is usable."""
    third = bones[_bone(finger, 3)]
    tip = bones.get(_bone(finger, 4))
    vec = pos[tip] - pos[third] if tip is not None else skeleton[third].end_site
    # A zero-length tip (some exporters write End Site 0 0 0) carries no direction.
    if vec is None or float(np.linalg.norm(vec)) <= _DEGENERATE * scale:
        return None
    return vec / float(np.linalg.norm(vec))


def _hand_palmar(pos: FloatArray, bones: dict[str, int], scale: float) -> FloatArray:
    """[3] unit palmar normal P = R x Y_h of the rest hand (see module docstring)."""
    distal = _unit(
        pos[bones[_bone("middle", 1)]] - pos[bones[_HAND]],
        _DEGENERATE * scale,
        "RightHand -> RightHandMiddle1",
    )
    radial = pos[bones[_bone("index", 1)]] - pos[bones[_bone("little", 1)]]
    radial = _unit(
        radial - (radial @ distal) * distal,
        _DEGENERATE * scale,
        "RightHandPinky1 -> RightHandIndex1 (across the palm)",
    )
    return np.cross(radial, distal)


def _finger_frames(
    skeleton: list[_Joint],
    bones: dict[str, int],
    pos: FloatArray,
    finger: str,
    palmar: FloatArray,
    scale: float,
) -> list[FloatArray]:
    """Rest frames [3, 3] (columns X hinge, Y along, Z palmar) of bones 1..3 of ``finger``."""
    names = [_bone(finger, k) for k in (1, 2, 3)]
    ys = [
        _unit(pos[bones[b]] - pos[bones[a]], _DEGENERATE * scale, f"{a} -> {b}")
        for a, b in itertools.pairwise(names)
    ]
    tip = _tip_direction(skeleton, bones, pos, finger, scale)
    ys.append(ys[1] if tip is None else tip)
    if finger == "thumb":
        toward_index = pos[bones[_bone("index", 1)]] - pos[bones[names[0]]]
        palmar = _unit(
            toward_index - (toward_index @ ys[0]) * ys[0],
            _DEGENERATE * scale,
            "the thumb pad direction (thumb toward RightHandIndex1)",
        )
    frames = []
    for name, y in zip(names, ys, strict=True):
        x = _unit(
            np.cross(y, palmar), _PARALLEL, f"the hinge of {name} (bone parallel to its palmar direction)"
        )
        frames.append(np.column_stack([x, y, np.cross(x, y)]))
    return frames


def _abd_flex(m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Abduction and flexion [n] (radians) of rotations ``m`` [n, 3, 3] = Rz @ Rx @ Ry."""
    abd = np.arctan2(-m[:, 0, 1], m[:, 1, 1])
    # Take the branch with |abd| <= 90 deg: otherwise a flexion past 90 deg would be read as
    # a flexion under 90 deg plus a 180 deg abduction, and clamping would hide the error.
    abd = (abd + np.pi / 2) % np.pi - np.pi / 2
    flex = np.arctan2(m[:, 2, 1], np.cos(abd) * m[:, 1, 1] - np.sin(abd) * m[:, 0, 1])
    return abd, flex


def _to_dofs(skeleton: list[_Joint], motion: FloatArray) -> FloatArray:
    """[n_frames, 20] unclamped DoFs (radians) in ``joints.DOF_NAMES`` order."""
    bones = _bone_index(skeleton)
    pos = _rest_positions(skeleton)
    scale = float(np.abs(pos - pos[bones[_HAND]]).max())
    palmar = _hand_palmar(pos, bones, scale)
    column = {name: i for i, name in enumerate(joints.DOF_NAMES)}
    dof = np.zeros((motion.shape[0], joints.N_DOFS), dtype=np.float64)
    for finger in joints.FINGERS:
        frames = _finger_frames(skeleton, bones, pos, finger, palmar, scale)
        parent = bones[_HAND]
        for seg, joint in enumerate(j for j in joints.JOINTS if j.finger == finger):
            bone = bones[_bone(finger, seg + 1)]
            rel = _relative_rotation(skeleton, motion, parent, bone)
            abd, flex = _abd_flex(frames[seg].T @ rel @ frames[seg])
            for d in joint.dofs:
                dof[:, column[d.name]] = abd if d.axis == "z" else flex
            parent = bone
    return dof


def parse_bvh_text(text: str) -> ImportedClip:
    """Import a BVH clip given as text; see the module docstring for the conventions.

    Raises ReferenceFormatError if the text is malformed or lacks a right-hand bone.
    """
    lines = text.removeprefix("\ufeff").splitlines()  # a BOM would hide 'HIERARCHY'
    if not any(line.strip() for line in lines):
        raise _fail("the text is empty (expected a HIERARCHY and a MOTION section)")
    start = next((i for i, t in enumerate(lines) if t.strip() == "MOTION"), None)
    if start is None:
        raise _fail("missing MOTION section")
    skeleton = _parse_hierarchy(lines[:start])
    n_channels = 0
    for j in skeleton:
        j.first_column = n_channels
        n_channels += len(j.channels)
    frame_time, motion = _parse_motion(lines, start + 1, n_channels)
    dof, clamped = joints.clamp_to_limits(_to_dofs(skeleton, motion), "BVH clip")
    return ImportedClip(fps=1.0 / frame_time, dof=dof, clamped=clamped)


def load_bvh(path_or_text: str | os.PathLike[str], *, is_text: bool = False) -> ImportedClip:
    """Import a BVH clip from a file path, or from the text itself when ``is_text``.

    Raises ReferenceFormatError if the clip is malformed (or not UTF-8 text) or lacks a
    right-hand bone; OSError if the file cannot be read.
    """
    if is_text:
        return parse_bvh_text(str(path_or_text))
    try:
        with open(path_or_text, encoding="utf-8-sig") as f:
            text = f.read()
    except UnicodeDecodeError as e:
        raise ReferenceFormatError(f"BVH file {os.fspath(path_or_text)!r} is not UTF-8 text: {e}") from None
    return parse_bvh_text(text)
