"""The object library (METHOD section 4): sphere, cube and cylinder with the size factor lambda.

Sizes at lambda = 1, density and friction are documented in docs/DESIGN.md "Objects".
World frame: Z up, metres; the table top is the plane z = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import mujoco
import numpy as np

from .errors import InvalidObjectError

Shape = Literal["sphere", "cube", "cylinder"]
SHAPES: tuple[str, ...] = get_args(Shape)

# Characteristic size D1 at lambda = 1 (m): sphere diameter, cube edge, cylinder diameter.
# A lambda = 0.75 sphere (7.5 cm, a baseball) is the median training object.
SIZE_AT_UNIT_SCALE: dict[str, float] = {"sphere": 0.10, "cube": 0.08, "cylinder": 0.07}
CYLINDER_LENGTH_RATIO = 20.0 / 7.0  # length / diameter: a 7 x 20 cm bottle at lambda = 1
DENSITY_KG_M3 = 300.0  # light wood / a hollow plastic toy
FRICTION = (1.0, 0.005, 0.0001)  # sliding, torsional, rolling (skin on wood, dry)
OBJECT_CONDIM = 4  # sliding + torsional friction: a held object cannot spin in place
# Stiffer contacts than MuJoCo's default (timeconst 0.02 s): a 0.004 s time constant (twice the
# timestep, the stable minimum) keeps fingers from sinking into the object under grip force.
CONTACT_SOLREF = (0.004, 1.0)
CONTACT_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)

SCALE_MIN = 0.25  # the paper tested 0.3 and 1.2; we accept a margin around them
SCALE_MAX = 1.5
MAX_OFFSET_M = 0.10  # object position on the table, relative to the scene origin

OBJECT_CONTYPE, OBJECT_CONAFFINITY = 2, 1
TABLE_CONTYPE, TABLE_CONAFFINITY = 4, 3


@dataclass(frozen=True)
class ObjectSpec:
    """A library object at rest on the table.

    ``offset``: (x, y) of the object's centre on the table, m. ``yaw``: rotation about
    world Z, rad. The default cylinder lies along world X, i.e. across the palm.
    ``solid=False`` makes free space: a ghost object and a table the hand passes through,
    to measure the hand's pure tracking (the "replay without an object" check).
    """

    shape: str = "sphere"
    scale: float = 0.75
    offset: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    solid: bool = True

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise InvalidObjectError(f"shape must be one of {list(SHAPES)}, got {self.shape!r}")
        _check_number("scale", self.scale, SCALE_MIN, SCALE_MAX)
        for name, v in zip(("offset[0]", "offset[1]"), self.offset, strict=True):
            _check_number(name, v, -MAX_OFFSET_M, MAX_OFFSET_M)
        _check_number("yaw", self.yaw, -math.pi, math.pi)

    @property
    def size(self) -> float:
        """Characteristic size at this scale (m): diameter or edge. eta divides by it."""
        return SIZE_AT_UNIT_SCALE[self.shape] * self.scale

    @property
    def half_height(self) -> float:
        """Height of the centre above the table when resting (m)."""
        return self.size / 2.0

    @property
    def geom_size(self) -> list[float]:
        half = self.size / 2.0
        if self.shape == "sphere":
            return [half, 0.0, 0.0]
        if self.shape == "cube":
            return [half, half, half]
        return [half, half * CYLINDER_LENGTH_RATIO, 0.0]

    @property
    def rest_pos(self) -> np.ndarray:
        """float64 [3], m: the centre of the object resting on the table."""
        return np.array([self.offset[0], self.offset[1], self.half_height])

    @property
    def rest_quat(self) -> np.ndarray:
        """float64 [4], (w, x, y, z): yaw about Z, and for the cylinder its axis along X."""
        yaw = np.array([math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2)])
        if self.shape != "cylinder":
            return yaw
        lay = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, yaw, lay)
        return out


def _check_number(name: str, v: object, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise InvalidObjectError(f"{name} must be a number in [{lo}, {hi}], got {v!r}")
    if not (math.isfinite(float(v)) and lo <= float(v) <= hi):
        raise InvalidObjectError(f"{name} must be a finite number in [{lo}, {hi}], got {v!r}")


def add_object(world: mujoco.MjsBody, obj: ObjectSpec) -> mujoco.MjsBody:
    """A free body named ``object`` with one geom ``object``, resting on the table."""
    body = world.add_body(name="object", pos=list(obj.rest_pos), quat=list(obj.rest_quat))
    body.add_freejoint(name="object")
    geom_type = {
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
        "cube": mujoco.mjtGeom.mjGEOM_BOX,
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    }[obj.shape]
    body.add_geom(
        name="object",
        type=geom_type,
        size=obj.geom_size,
        density=DENSITY_KG_M3,
        friction=list(FRICTION),
        condim=OBJECT_CONDIM,
        solref=list(CONTACT_SOLREF),
        solimp=list(CONTACT_SOLIMP),
        contype=OBJECT_CONTYPE if obj.solid else 0,
        conaffinity=OBJECT_CONAFFINITY if obj.solid else 0,
        rgba=[0.25, 0.55, 0.85, 1.0 if obj.solid else 0.3],
    )
    return body


def add_table(world: mujoco.MjsBody, solid: bool = True) -> None:
    """The table top: the plane z = 0, a half-space, so nothing pinched against it can
    tunnel through (its 60 x 60 cm size only matters for drawing)."""
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[0.0, 0.0, 0.0],
        size=[0.30, 0.30, 0.01],
        friction=list(FRICTION),
        contype=TABLE_CONTYPE,
        conaffinity=TABLE_CONAFFINITY if solid else OBJECT_CONTYPE,
        rgba=[0.55, 0.45, 0.35, 1.0],
    )
