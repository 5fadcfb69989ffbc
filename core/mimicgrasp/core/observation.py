"""The observation s_t of eq. 1, its layout derived from the joint table (docs/DESIGN.md
"Observation").

All positions and velocities are in the hand (palm) frame: X radial, Y distal, Z palmar;
metres, radians, seconds. The 15 values the paper leaves unexplained (199 - 184) are the
vector from each fingertip to the nearest point of the object's surface (5 x 3), which tells
the policy where the surface is for any shape.

Two layouts (docs/DESIGN.md "Observation"): ``paper``, the 199 values above, and
``general``, the same 199 followed by what a general object and approach need: the object's
extents and principal axes, world up and the approach axis, and the palm-to-surface vector,
all in the hand frame (220 values). Each policy file names its layout by hash; a file of any
other layout is refused at load (policy.py).
"""

from __future__ import annotations

import functools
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


PAPER_FIELDS: tuple[Field, ...] = (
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
GENERAL_FIELDS: tuple[Field, ...] = (
    *PAPER_FIELDS,
    Field("object_extents", (3,), "m", "full extents along the object's principal axes (object_axes' rows)"),
    Field("object_axes", (3, 3), "1", "the object's principal axes of inertia (unit rows), hand frame"),
    Field("up", (3,), "1", "world up (+Z), hand frame: tells an approach from above from one from the side"),
    Field("approach_axis", (3,), "1", "the direction of the wrist's approach motion (unit), hand frame"),
    Field("palm_to_surface", (3,), "m", "palm surface to the nearest object point, hand frame"),
)


def _offsets(fields: tuple[Field, ...]) -> dict[str, slice]:
    out: dict[str, slice] = {}
    start = 0
    for f in fields:
        out[f.name] = slice(start, start + f.size)
        start += f.size
    return out


@dataclass(frozen=True)
class Layout:
    """One observation layout: its fields in order, their slices, size and hash."""

    name: str
    fields: tuple[Field, ...]

    @functools.cached_property
    def slices(self) -> dict[str, slice]:
        return _offsets(self.fields)

    @functools.cached_property
    def size(self) -> int:
        return sum(f.size for f in self.fields)

    def document(self) -> dict[str, object]:
        """The layout as JSON-ready data: field names, shapes, units, row labels (the paper
        layout's document, and so its hash, is the one the first policies were made with)."""
        slices = self.slices
        return {
            "size": self.size,
            "frame": "hand (palm): X radial, Y distal, Z palmar",
            "joints": list(JOINT_NAMES),
            "fingers": list(FINGERS),
            "fields": [
                {
                    "name": f.name,
                    "shape": list(f.shape),
                    "unit": f.unit,
                    "start": slices[f.name].start,
                    "doc": f.doc,
                }
                for f in self.fields
            ],
        }

    @functools.cached_property
    def hash(self) -> str:
        """What a policy file carries (``obs_layout_hash``): a policy of another is refused."""
        return hashlib.sha256(json.dumps(self.document(), sort_keys=True).encode()).hexdigest()[:16]


PAPER = Layout("paper", PAPER_FIELDS)
GENERAL = Layout("general", GENERAL_FIELDS)
LAYOUTS: dict[str, Layout] = {layout.name: layout for layout in (PAPER, GENERAL)}
LAYOUT_BY_HASH: dict[str, Layout] = {layout.hash: layout for layout in LAYOUTS.values()}

# The paper layout, by the names the core used before it had two: the compiled step writes
# these 199 values, and the general layout's first 199 are the same.
FIELDS = PAPER_FIELDS
SLICES: dict[str, slice] = PAPER.slices
OBS_SIZE: int = PAPER.size
OBS_LAYOUT_HASH: str = PAPER.hash


def layout_document() -> dict[str, object]:
    """The paper layout's document (``Layout.document``)."""
    return PAPER.document()


def is_prefix(first: Layout, whole: Layout) -> bool:
    """Whether ``whole``'s observation begins with ``first``'s, field for field (so a policy of
    ``first`` reads the first ``first.size`` values of a ``whole`` observation)."""
    return whole.fields[: len(first.fields)] == first.fields


def layout_named(name: str) -> Layout:
    """The layout called ``name``; InvalidInputError naming the known ones otherwise."""
    try:
        return LAYOUTS[name]
    except KeyError:
        from .errors import InvalidInputError

        raise InvalidInputError(f"observation layout must be one of {list(LAYOUTS)}, got {name!r}") from None


def assemble(parts: dict[str, np.ndarray], layout: Layout = PAPER) -> np.ndarray:
    """float64 [layout.size] from one array per field (shapes as in layout.fields)."""
    out = np.empty(layout.size)
    for f in layout.fields:
        out[layout.slices[f.name]] = np.ravel(parts[f.name])
    return out


def field(obs: np.ndarray, name: str, layout: Layout = PAPER) -> np.ndarray:
    """View of one field of an observation (float [..., layout.size]) with its shape."""
    f = next(x for x in layout.fields if x.name == name)
    return obs[..., layout.slices[name]].reshape(*obs.shape[:-1], *f.shape)
