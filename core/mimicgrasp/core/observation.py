"""The observation s_t of eq. 1, its layout derived from the joint table (docs/DESIGN.md
"Observation").

All positions and velocities are in the hand (palm) frame: X radial, Y distal, Z palmar;
metres, radians, seconds. The 15 values the paper leaves unexplained (199 - 184) are the
vector from each fingertip to the nearest point of the object's surface (5 x 3), which tells
the policy where the surface is for any shape.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

from .joints import FINGERS, JOINT_NAMES, N_JOINTS


@dataclass(frozen=True)
class Field:
    name: str
    shape: tuple[int, ...]
    unit: str
    doc: str

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))


FIELDS: tuple[Field, ...] = (
    Field("phase", (1,), "1", "phi_t = t / n, 0 at the start, 1 at the end (eq. 1)"),
    Field("scale", (1,), "1", "lambda, the object's size factor"),
    Field("tip_distance_sum", (1,), "m", "d^rho_t, sum of fingertip-to-surface distances (eq. 2)"),
    Field("centroid_distance", (1,), "m", "d^c_t, fingertip centroid to object centre (eq. 3, 14)"),
    Field("joint_pos", (N_JOINTS, 3), "m", "p_t, joint anchor positions, hand frame"),
    Field("joint_angle", (N_JOINTS, 3), "rad", "r_t, Euler (X, Y, Z) per joint; locked axes 0"),
    Field(
        "joint_vel",
        (N_JOINTS, 3),
        "m/s",
        "v_t, joint anchor velocities over the last control step, hand frame",
    ),
    Field("joint_ang_vel", (N_JOINTS, 3), "rad/s", "omega_t, joint rates (X, Y, Z); locked axes 0"),
    Field("tip_to_surface", (len(FINGERS), 3), "m", "fingertip surface to nearest object point, hand frame"),
)


def _offsets() -> dict[str, slice]:
    out: dict[str, slice] = {}
    start = 0
    for f in FIELDS:
        out[f.name] = slice(start, start + f.size)
        start += f.size
    return out


SLICES: dict[str, slice] = _offsets()
OBS_SIZE: int = sum(f.size for f in FIELDS)


def layout_document() -> dict[str, object]:
    """The layout as JSON-ready data: field names, shapes, units, row labels."""
    return {
        "size": OBS_SIZE,
        "frame": "hand (palm): X radial, Y distal, Z palmar",
        "joints": list(JOINT_NAMES),
        "fingers": list(FINGERS),
        "fields": [
            {
                "name": f.name,
                "shape": list(f.shape),
                "unit": f.unit,
                "start": SLICES[f.name].start,
                "doc": f.doc,
            }
            for f in FIELDS
        ],
    }


# A policy trained on another layout must be refused: its file carries this hash.
OBS_LAYOUT_HASH: str = hashlib.sha256(json.dumps(layout_document(), sort_keys=True).encode()).hexdigest()[:16]


def assemble(parts: dict[str, np.ndarray]) -> np.ndarray:
    """float64 [OBS_SIZE] from one array per field (shapes as in FIELDS)."""
    out = np.empty(OBS_SIZE)
    for f in FIELDS:
        out[SLICES[f.name]] = np.ravel(parts[f.name])
    return out


def field(obs: np.ndarray, name: str) -> np.ndarray:
    """View of one field of an observation (float [..., OBS_SIZE]) with its shape."""
    f = next(x for x in FIELDS if x.name == name)
    return obs[..., SLICES[name]].reshape(*obs.shape[:-1], *f.shape)
