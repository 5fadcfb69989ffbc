"""The one joint table of the hand (paper Table 1; docs/DESIGN.md section "Hand").

Everything that needs joint or DoF names, their order, limits or counts derives from
``JOINTS`` / ``DOFS`` below: the MuJoCo model, the observation layout, the action order, the
API names, ONNX metadata and the README table. A test pins this table against the compiled
MuJoCo model.

Frames (docs/DESIGN.md): each segment's local frame has X along the hinge (flexion) axis,
Y along the segment and Z = X x Y pointing out of the palm (palmar). Positive X rotation is
flexion (curling toward the palm); positive Z rotation is abduction toward the little-finger
(ulnar) side. A two-DoF joint applies Z first, then X: R = Rz(abd) @ Rx(flex).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np

Axis = Literal["x", "z"]

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
SEGMENTS: tuple[str, ...] = ("proximal", "middle", "distal")


@dataclass(frozen=True)
class Dof:
    """One hinge degree of freedom."""

    name: str
    joint: str
    axis: Axis
    lower_deg: float
    upper_deg: float
    rest_deg: float
    """Relaxed hand pose (the episode's initial pose), degrees."""

    @property
    def lower(self) -> float:
        return math.radians(self.lower_deg)

    @property
    def upper(self) -> float:
        return math.radians(self.upper_deg)

    @property
    def rest(self) -> float:
        return math.radians(self.rest_deg)


@dataclass(frozen=True)
class Joint:
    """One of the 15 anatomical joints; it carries one or two DoFs."""

    name: str
    finger: str
    segment: int
    """0 proximal, 1 middle, 2 distal: the segment this joint moves."""
    anatomical: str
    dofs: tuple[Dof, ...]


# Table 1 limits, degrees: (X lower, X upper), (Z lower, Z upper) or None when locked.
_LIMITS: dict[tuple[str, int], tuple[tuple[float, float], tuple[float, float] | None]] = {
    ("finger", 0): ((-5.0, 90.0), (-20.0, 20.0)),
    ("finger", 1): ((0.0, 90.0), None),
    ("finger", 2): ((0.0, 45.0), None),
    ("thumb", 0): ((-60.0, 30.0), (-50.0, 50.0)),
    ("thumb", 1): ((0.0, 90.0), None),
    ("thumb", 2): ((0.0, 90.0), None),
}

_ANATOMICAL = {
    "thumb": ("cmc", "mcp", "ip"),
    "finger": ("mcp", "pip", "dip"),
}

# Relaxed resting hand (flexion, abduction) in degrees, within Table 1. A relaxed human hand
# rests slightly flexed, each finger a little more than its radial neighbour (the "cascade");
# values follow the resting posture reported by Bain et al. 2015 (J Hand Surg Eur 40(4)).
_REST: dict[str, tuple[tuple[float, float], float, float]] = {
    "thumb": ((0.0, 0.0), 10.0, 5.0),
    "index": ((10.0, -4.0), 15.0, 5.0),
    "middle": ((12.0, 0.0), 18.0, 6.0),
    "ring": ((14.0, 3.0), 20.0, 7.0),
    "little": ((16.0, 6.0), 22.0, 8.0),
}


def _build() -> tuple[Joint, ...]:
    joints: list[Joint] = []
    for finger in FINGERS:
        kind = "thumb" if finger == "thumb" else "finger"
        rest_prox, rest_mid, rest_dist = _REST[finger]
        for seg in range(3):
            anatomical = _ANATOMICAL[kind][seg]
            name = f"{finger}_{anatomical}"
            (xlo, xhi), zlim = _LIMITS[(kind, seg)]
            dofs: list[Dof] = []
            if zlim is not None:  # the proximal joints: Table 1 gives them a Z range
                flex_rest, abd_rest = rest_prox
                # Z (abduction) is listed first because it is applied first (see module doc).
                dofs.append(Dof(f"{name}_abd", name, "z", zlim[0], zlim[1], abd_rest))
                dofs.append(Dof(f"{name}_flex", name, "x", xlo, xhi, flex_rest))
            else:
                rest = rest_mid if seg == 1 else rest_dist
                dofs.append(Dof(f"{name}_flex", name, "x", xlo, xhi, rest))
            joints.append(Joint(name, finger, seg, anatomical, tuple(dofs)))
    return tuple(joints)


JOINTS: tuple[Joint, ...] = _build()
DOFS: tuple[Dof, ...] = tuple(d for j in JOINTS for d in j.dofs)

JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
DOF_NAMES: tuple[str, ...] = tuple(d.name for d in DOFS)
N_JOINTS: int = len(JOINTS)
N_DOFS: int = len(DOFS)
N_FINGERS: int = len(FINGERS)

DOF_LOWER: tuple[float, ...] = tuple(d.lower for d in DOFS)
DOF_UPPER: tuple[float, ...] = tuple(d.upper for d in DOFS)
DOF_REST: tuple[float, ...] = tuple(d.rest for d in DOFS)

# For every DoF: (joint index, Euler slot 0=X 1=Y 2=Z) in the paper's n x 15 x 3 layout.
DOF_EULER_SLOT: tuple[tuple[int, int], ...] = tuple(
    (ji, 0 if d.axis == "x" else 2) for ji, j in enumerate(JOINTS) for d in j.dofs
)
# Index of each finger's flexion DoFs, proximal to distal (used by the curl baseline).
FLEXION_DOFS: dict[str, tuple[int, ...]] = {
    f: tuple(i for i, d in enumerate(DOFS) if d.axis == "x" and d.joint.startswith(f + "_")) for f in FINGERS
}


CLAMP_REPORT_TOL = 1e-6  # rad: float noise at a limit (a straight joint read as -1e-9) is silent


def clamp_to_limits(dof: np.ndarray, source: str) -> tuple[np.ndarray, tuple[str, ...]]:
    """Clip float [n, 20] rad to Table 1; warn once, naming each DoF that really was out.

    Returns the clipped array and the names of the DoFs reported."""
    clipped = np.clip(dof, np.asarray(DOF_LOWER), np.asarray(DOF_UPPER))
    excess = np.abs(dof - clipped).max(axis=0)
    out = [i for i in range(N_DOFS) if excess[i] > CLAMP_REPORT_TOL]
    if out:
        detail = ", ".join(f"{DOF_NAMES[i]} (by up to {math.degrees(excess[i]):.1f} deg)" for i in out)
        warnings.warn(
            f"{source} exceeds the Table 1 joint limits; clamped {detail}", UserWarning, stacklevel=3
        )
    return clipped, tuple(DOF_NAMES[i] for i in out)


def markdown_table() -> str:
    """The joint table as docs/API.md shows it (a test keeps it in step)."""
    rows = [
        "| # | DoF | joint | axis | lower (deg) | upper (deg) | rest (deg) |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, d in enumerate(DOFS):
        kind = "flexion (X)" if d.axis == "x" else "abduction (Z)"
        rows.append(
            f"| {i} | `{d.name}` | {d.joint} | {kind} | {d.lower_deg:g} | {d.upper_deg:g} | {d.rest_deg:g} |"
        )
    return "\n".join(rows)
