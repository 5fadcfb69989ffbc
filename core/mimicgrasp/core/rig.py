"""The GLB's skeleton: bone names for each engine convention and side, and the bind pose
as each bone's own (rest) transform (docs/API.md "Skeletons").

Every skeleton carries the 16 driven bones (the wrist, then the joint table). ``webxr`` adds
the still bones of the WebXR hand (the four fingers' metacarpals between the wrist and their
proximal phalanges, and a tip on every distal phalanx), so that it has all 25 joints that
three.js's hand models look up by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from .hand import HandSpec
from .handmesh import HandMesh, parent_of
from .joints import JOINTS

Skeleton = Literal["native", "mixamo", "webxr", "vrm"]
Side = Literal["right", "left"]
SKELETONS: tuple[str, ...] = get_args(Skeleton)
SIDES: tuple[str, ...] = get_args(Side)

_MIXAMO = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "little": "Pinky"}
_VRM = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "little": "Little"}
_VRM_SEGMENT = {
    "thumb": ("Metacarpal", "Proximal", "Distal"),
    "finger": ("Proximal", "Intermediate", "Distal"),
}
_WEBXR = {
    "thumb": "thumb",
    "index": "index-finger",
    "middle": "middle-finger",
    "ring": "ring-finger",
    "little": "pinky-finger",
}
_WEBXR_SEGMENT = {
    "thumb": ("metacarpal", "phalanx-proximal", "phalanx-distal"),
    "finger": ("phalanx-proximal", "phalanx-intermediate", "phalanx-distal"),
}


@dataclass(frozen=True)
class Bone:
    """name; parent: index in the bone list (-1 for the wrist); driven: index among the 16
    driven bones (0 wrist, 1 + joint-table index) or None for a still bone; local: float
    [4, 4] the rest transform in the parent's frame; bind: float [4, 4] hand frame."""

    name: str
    parent: int
    driven: int | None
    local: np.ndarray
    bind: np.ndarray


def driven_names(skeleton: Skeleton, side: Side = "right") -> list[str]:
    """The 16 driven bones' names: wrist first, then the joint table's order."""
    kind = ("thumb", "finger")
    if skeleton == "native":
        suffix = "" if side == "right" else "_l"
        return [f"wrist{suffix}", *(f"{j.name}{suffix}" for j in JOINTS)]
    if skeleton == "mixamo":
        # Mixamo's ':' is left out: three.js strips it from node names, as its FBX loader does.
        s = side.capitalize()
        return [f"mixamorig{s}Hand", *(f"mixamorig{s}Hand{_MIXAMO[j.finger]}{j.segment + 1}" for j in JOINTS)]
    if skeleton == "vrm":
        return [
            f"{side}Hand",
            *(f"{side}{_VRM[j.finger]}{_VRM_SEGMENT[kind[j.finger != 'thumb']][j.segment]}" for j in JOINTS),
        ]
    return [
        "wrist",
        *(f"{_WEBXR[j.finger]}-{_WEBXR_SEGMENT[kind[j.finger != 'thumb']][j.segment]}" for j in JOINTS),
    ]


def _translation(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = t
    return out


def bones(mesh: HandMesh, hand: HandSpec, skeleton: Skeleton, side: Side = "right") -> list[Bone]:
    """The skeleton's bones in the right hand's hand frame (the writer mirrors a left hand),
    parents before children."""
    names = driven_names(skeleton, side)
    out: list[Bone] = []
    index: dict[int, int] = {}  # driven bone -> position in ``out``
    for k in range(len(names)):
        parent = parent_of(k)
        bind = mesh.bind[k]
        if skeleton == "webxr" and k > 0 and JOINTS[k - 1].segment == 0 and JOINTS[k - 1].finger != "thumb":
            # A still metacarpal on the wrist, at the proximal phalanx's root but for the
            # bone's length back toward the wrist (half the way to the wrist's centre).
            root = bind[:3, 3]
            meta = _translation(np.array([root[0], root[1] / 2, root[2]]))
            out.append(Bone(f"{_WEBXR[JOINTS[k - 1].finger]}-metacarpal", 0, None, meta, meta))
            meta_at = len(out) - 1
            out.append(Bone(names[k], meta_at, k, np.linalg.inv(meta) @ bind, bind))
        else:
            local = np.eye(4) if parent < 0 else np.linalg.inv(mesh.bind[parent]) @ bind
            out.append(Bone(names[k], -1 if parent < 0 else index[parent], k, local, bind))
        index[k] = len(out) - 1
        if skeleton == "webxr" and k > 0 and JOINTS[k - 1].segment == 2:
            finger = JOINTS[k - 1].finger
            tip = _translation(np.array([0.0, hand.segment_length(finger, 2), 0.0]))
            out.append(Bone(f"{_WEBXR[finger]}-tip", index[k], None, tip, bind @ tip))
    return out
