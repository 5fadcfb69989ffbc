"""The object model (METHOD section 4, extended): every form of ``ObjectSpec``.

- the paper's form: sphere, cube and cylinder with the size factor lambda (``scale``);
- sized primitives, full extents in metres: ``box`` (``size`` x, y, z), ``sphere``
  (``radius``), ``cylinder`` and ``capsule`` (``radius``, ``height`` end to end, axis along
  the object's own z), ``ellipsoid`` (``size`` x, y, z);
- an uploaded mesh: ``shape="mesh"``, ``mesh`` its id (``meshes.py``), ``scale`` an optional
  multiplier of its stored size; simulated as its convex hulls, drawn as itself.

Every form takes an ``orientation`` (x, y, z, w), a unit quaternion in the world frame, and
rests on the table with its lowest point on it. Sizes at lambda = 1, the characteristic size,
density and friction are documented in docs/DESIGN.md "Objects" and "Object model".
World frame: Z up, metres; the table top is the plane z = 0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, get_args

import mujoco
import numpy as np

from .config import TIMESTEP_S
from .errors import InvalidObjectError

if TYPE_CHECKING:
    from .meshes import MeshAsset

Shape = Literal["sphere", "cube", "cylinder"]
SHAPES: tuple[str, ...] = get_args(Shape)  # the paper's shapes, sized by lambda
SizedShape = Literal["box", "sphere", "cylinder", "capsule", "ellipsoid"]
SIZED_SHAPES: tuple[str, ...] = get_args(SizedShape)
ALL_SHAPES: tuple[str, ...] = (*SHAPES, *(s for s in SIZED_SHAPES if s not in SHAPES))
MESH = "mesh"  # the shape of the mesh form
# The size fields each sized shape takes (all of them, and no other).
SIZE_FIELDS: dict[str, tuple[str, ...]] = {
    "box": ("size",),
    "sphere": ("radius",),
    "cylinder": ("radius", "height"),
    "capsule": ("radius", "height"),
    "ellipsoid": ("size",),
}
# A hand-sized object: every full extent (edge, diameter, height) within these, m. Below
# 1.5 cm a fingertip (about 1.6 cm across) covers it; above 25 cm it is past the hand's span.
EXTENT_MIN_M, EXTENT_MAX_M = 0.015, 0.25
UNIT_QUAT_TOLERANCE = 1e-6  # |1 - |q|| at most this: a unit quaternion, not a rotation + scale

# Characteristic size D1 at lambda = 1 (m): sphere diameter, cube edge, cylinder diameter.
# A lambda = 0.75 sphere (7.5 cm, a baseball) is the median training object.
SIZE_AT_UNIT_SCALE: dict[str, float] = {"sphere": 0.10, "cube": 0.08, "cylinder": 0.07}
CYLINDER_LENGTH_RATIO = 20.0 / 7.0  # length / diameter: a 7 x 20 cm bottle at lambda = 1
DENSITY_KG_M3 = 300.0  # light wood / a hollow plastic toy
FRICTION = (1.0, 0.005, 0.0001)  # sliding, torsional, rolling (skin on wood, dry)
OBJECT_CONDIM = 4  # sliding + torsional friction: a held object cannot spin in place
# Stiffer contacts than MuJoCo's default (timeconst 0.02 s): an 8 ms time constant (twice the
# 4 ms timestep, the least MuJoCo allows) keeps fingers from sinking into the object under
# grip force. The object's geoms take precedence (OBJECT_PRIORITY) in every contact they make,
# with a finger or the table, so these are its contacts' parameters, not an even mix with the
# other geom's defaults (docs/DESIGN.md "Physics cost").
CONTACT_SOLREF = (2 * TIMESTEP_S, 1.0)
CONTACT_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
OBJECT_PRIORITY = 1

SCALE_MIN = 0.25  # the paper tested 0.3 and 1.2; we accept a margin around them
SCALE_MAX = 1.5
MAX_OFFSET_M = 0.10  # object position on the table, relative to the scene origin

OBJECT_CONTYPE, OBJECT_CONAFFINITY = 2, 1
TABLE_CONTYPE, TABLE_CONAFFINITY = 4, 3


# A mesh's family (``size_factor``) by how much of its bounding box it fills: a box fills all
# of it, a cylinder pi/4 (0.79), a sphere pi/6 (0.52); the thresholds lie between them.
MESH_FAMILY_FILL = (("cube", 0.9), ("cylinder", 0.65), ("sphere", 0.0))

# The paper's shape whose lambda a sized shape reports to the policy (``size_factor``).
_FAMILY = {
    "box": "cube",
    "sphere": "sphere",
    "cylinder": "cylinder",
    "capsule": "cylinder",
    "ellipsoid": "sphere",
}
_GEOM_TYPE = {
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "cube": mujoco.mjtGeom.mjGEOM_BOX,
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}
# The paper's cylinder lies along world X (across the palm): 90 degrees about Y, (w, x, y, z).
_LYING = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)


@dataclass(frozen=True)
class ObjectSpec:
    """An object at rest on the table (docs/DESIGN.md "Object model").

    The paper's form: ``shape`` sphere, cube or cylinder and ``scale`` lambda (0.75 when no
    size field is given). A sized form: ``shape`` and exactly its fields of ``SIZE_FIELDS``
    (``size`` full extents x, y, z; ``radius``; ``height`` end to end), metres, no ``scale``.
    ``orientation``: (x, y, z, w), a unit quaternion in the world frame, of the shape's own
    frame (identity: a box's z, a cylinder's or capsule's axis vertical); None keeps the
    default pose, which for the paper's cylinder lies along world X (across the palm).
    ``offset``: (x, y) of the object's centre on the table, m. ``yaw``: a rotation about world
    Z after the orientation, rad. The object rests with its lowest point on the table.
    ``solid=False`` makes free space: a ghost object and a table the hand passes through,
    to measure the hand's pure tracking (the "replay without an object" check).
    """

    shape: str = "sphere"
    scale: float | None = None
    offset: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    solid: bool = True
    size_xyz: tuple[float, float, float] | None = None  # the wire's ``size``
    radius: float | None = None
    height: float | None = None
    orientation: tuple[float, float, float, float] | None = None
    mesh: str | None = None  # the mesh form's id (shape "mesh")
    mirrored: bool = False  # the mesh reflected through its own x = 0 (mirror.mirror_object)

    def __post_init__(self) -> None:
        if self.shape not in (*ALL_SHAPES, MESH):
            raise InvalidObjectError(f"shape must be one of {[*ALL_SHAPES, MESH]}, got {self.shape!r}")
        given = [f for f, v in self._size_fields().items() if v is not None]
        if self.mesh is not None and self.shape == "sphere":  # the default shape: the mesh form
            object.__setattr__(self, "shape", MESH)
        if self.shape == MESH or self.mesh is not None:
            self._check_mesh(given)
        elif not given:
            if self.shape not in SHAPES:
                need = " and ".join(SIZE_FIELDS[self.shape])
                raise InvalidObjectError(f"shape {self.shape!r} needs {need} (metres), got none")
            if self.scale is None:
                object.__setattr__(self, "scale", 0.75)
            _check_number("scale", self.scale, SCALE_MIN, SCALE_MAX)
        else:
            self._check_sized(given)
        for name, v in zip(("offset[0]", "offset[1]"), self.offset, strict=True):
            _check_number(name, v, -MAX_OFFSET_M, MAX_OFFSET_M)
        _check_number("yaw", self.yaw, -math.pi, math.pi)
        if self.orientation is not None:
            bound = 1.0 + UNIT_QUAT_TOLERANCE
            q = _numbers("orientation", self.orientation, 4, -bound, bound)
            norm = math.sqrt(sum(v * v for v in q))
            if abs(norm - 1.0) > UNIT_QUAT_TOLERANCE:
                raise InvalidObjectError(
                    f"orientation must be a unit quaternion [x, y, z, w] (length within "
                    f"{UNIT_QUAT_TOLERANCE} of 1), got {list(self.orientation)!r} of length {norm:.9g}"
                )
            object.__setattr__(self, "orientation", q)

    def _check_mesh(self, given: list[str]) -> None:
        if self.shape != MESH:
            raise InvalidObjectError(
                f"mesh names an uploaded mesh: give shape or mesh, not both (got shape {self.shape!r})"
            )
        if self.mesh is None:
            raise InvalidObjectError("shape 'mesh' needs mesh, the id POST /objects answered")
        if given:
            raise InvalidObjectError(f"a mesh is sized by its upload and scale, not {', '.join(given)}")
        if self.scale is None:
            object.__setattr__(self, "scale", 1.0)
        _check_number("scale", self.scale, SCALE_MIN, SCALE_MAX)
        extents = np.asarray(self.asset.extents) * float(self.scale or 0.0)
        if (extents < EXTENT_MIN_M - 1e-9).any() or (extents > EXTENT_MAX_M + 1e-9).any():
            got = ", ".join(f"{e:.4g}" for e in extents)
            raise InvalidObjectError(
                f"scale {self.scale!r} makes the mesh's extents ({got}) m; each must be within "
                f"[{EXTENT_MIN_M}, {EXTENT_MAX_M}] m"
            )

    @property
    def asset(self) -> MeshAsset:
        """The mesh form's canonical mesh and hulls (meshes.REGISTRY; UnknownMeshError)."""
        from .meshes import resolve

        return resolve(str(self.mesh))

    def hull_points(self) -> list[np.ndarray]:
        """The mesh form's hulls in the object's own frame, scaled (and reflected where
        ``mirrored``): float [k, 3] m each."""
        flip = np.array([-1.0 if self.mirrored else 1.0, 1.0, 1.0]) * float(self.scale or 0.0)
        return [h * flip for h in self.asset.hulls]

    def _check_sized(self, given: list[str]) -> None:
        if self.shape not in SIZE_FIELDS:
            raise InvalidObjectError(
                f"shape {self.shape!r} takes scale (lambda), not {', '.join(given)}; a sized cube is a 'box'"
            )
        if self.scale is not None:
            raise InvalidObjectError(
                f"scale (lambda) is the paper's form; give scale or {' and '.join(SIZE_FIELDS[self.shape])}"
                f" for shape {self.shape!r}, not both (got scale {self.scale!r})"
            )
        need = SIZE_FIELDS[self.shape]
        fields = self._size_fields()
        for f, v in fields.items():  # an extra field first: it says more than a missing one
            if f not in need and v is not None:
                takes = " and ".join(need)
                raise InvalidObjectError(f"shape {self.shape!r} takes {takes}, not {f} (got {v!r})")
        for f in need:
            if fields[f] is None:
                raise InvalidObjectError(f"shape {self.shape!r} needs {' and '.join(need)}; {f} is missing")
        if self.size_xyz is not None:
            xyz = _numbers("size", self.size_xyz, 3, EXTENT_MIN_M, EXTENT_MAX_M)
            object.__setattr__(self, "size_xyz", xyz)
        if self.radius is not None:
            _check_number("radius", self.radius, EXTENT_MIN_M / 2, EXTENT_MAX_M / 2)
        if self.height is not None:
            _check_number("height", self.height, EXTENT_MIN_M, EXTENT_MAX_M)
        r, h = self.radius, self.height
        if self.shape == "capsule" and r is not None and h is not None and not h > 2.0 * r:
            raise InvalidObjectError(
                f"height of a capsule (end to end) must exceed 2 * radius = {2.0 * r!r}, got {h!r}"
            )

    def _size_fields(self) -> dict[str, object]:
        """The size fields by their wire names."""
        return {"size": self.size_xyz, "radius": self.radius, "height": self.height}

    @property
    def paper_form(self) -> bool:
        """Whether this is the paper's form (shape and lambda)."""
        return self.shape != MESH and self.size_xyz is None and self.radius is None and self.height is None

    @property
    def extents(self) -> tuple[float, float, float]:
        """Full extents along the shape's own axes x, y, z (m); the axis of a cylinder or
        capsule is its z."""
        if self.paper_form:
            g = self.geom_size
            if self.shape == "cylinder":
                return (2 * g[0], 2 * g[0], 2 * g[1])
            d = 2 * g[0]
            return (d, d, d)
        if self.shape == MESH:
            e = np.asarray(self.asset.extents) * float(self.scale or 0.0)
            return (float(e[0]), float(e[1]), float(e[2]))
        if self.size_xyz is not None:
            return self.size_xyz
        d = 2.0 * float(self.radius or 0.0)
        return (d, d, d) if self.height is None else (d, d, float(self.height))

    @property
    def size(self) -> float:
        """Characteristic size D (m): the middle of the three extents, the width a hand
        closes across (docs/DESIGN.md "Object model"). eta divides by it."""
        return self.size_at_scale if self.paper_form else sorted(self.extents)[1]

    @property
    def size_at_scale(self) -> float:
        """The paper's form: diameter or edge at this lambda (m)."""
        return SIZE_AT_UNIT_SCALE[self.shape] * float(self.scale or 0.0)

    @property
    def size_factor(self) -> float:
        """lambda, or for a sized form the lambda of the paper's shape of its family (box:
        cube; cylinder, capsule: cylinder; sphere, ellipsoid: sphere) with the same
        characteristic size. The policy observes it; the wrist pinches below a value of it."""
        if self.paper_form:
            return float(self.scale or 0.0)
        return self.size / SIZE_AT_UNIT_SCALE[self.family]

    @property
    def family(self) -> str:
        """The paper's shape whose lambda this object reports (docs/DESIGN.md "Object model");
        a mesh's by how much of its bounding box it fills (``MESH_FAMILY_FILL``)."""
        if self.shape != MESH:
            return _FAMILY.get(self.shape, self.shape)
        asset = self.asset
        fill = asset.volume / float(np.prod(asset.extents))
        return next(name for name, least in MESH_FAMILY_FILL if fill >= least)

    @functools.cached_property
    def half_height(self) -> float:
        """Height of the centre above the table when resting (m): half the vertical extent of
        the oriented shape, exact for each primitive (an ellipsoid's by its support function).
        Computed once (the planner reads it hundreds of times; a field change is a new spec)."""
        if self.paper_form and self.orientation is None:
            return self.size_at_scale / 2.0
        if self.shape == MESH:  # as it rests (it may have toppled from where it was placed)
            return self.lowest_below_centre(self.rest_quat)
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, np.asarray(self.own_quat))
        up = r.reshape(3, 3)[2]  # the world z component of each of the shape's own axes
        g = self.geom_size
        if self.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
            return g[0]
        if self.geom_type == mujoco.mjtGeom.mjGEOM_BOX:
            return float(np.sum(np.abs(up) * g))
        if self.geom_type == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            return float(np.linalg.norm(up * g))
        axial = abs(float(up[2])) * g[1]
        if self.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
            return axial + g[0]
        return axial + g[0] * math.sqrt(max(0.0, 1.0 - float(up[2]) ** 2))

    @property
    def geom_type(self) -> mujoco.mjtGeom:
        return mujoco.mjtGeom.mjGEOM_MESH if self.shape == MESH else _GEOM_TYPE[self.shape]

    @property
    def geom_size(self) -> list[float]:
        """MuJoCo's size of the geom: half extents, radius, or radius and half length."""
        if self.paper_form:
            half = self.size_at_scale / 2.0
            if self.shape == "sphere":
                return [half, 0.0, 0.0]
            if self.shape == "cube":
                return [half, half, half]
            return [half, half * CYLINDER_LENGTH_RATIO, 0.0]
        if self.size_xyz is not None:
            return [v / 2.0 for v in self.size_xyz]
        r, h = float(self.radius or 0.0), self.height
        if h is None:
            return [r, 0.0, 0.0]
        return [r, h / 2.0 - r, 0.0] if self.shape == "capsule" else [r, h / 2.0, 0.0]

    @property
    def rest_pos(self) -> np.ndarray:
        """float64 [3], m: the centre of the object resting on the table."""
        return np.array([self.offset[0], self.offset[1], self.half_height])

    @property
    def own_quat(self) -> tuple[float, float, float, float]:
        """(w, x, y, z): the shape's own frame before the yaw (``orientation``, normalised,
        or the default pose)."""
        if self.orientation is None:
            return _LYING if self.paper_form and self.shape == "cylinder" else (1.0, 0.0, 0.0, 0.0)
        x, y, z, w = self.orientation
        n = math.sqrt(x * x + y * y + z * z + w * w)
        return (w / n, x / n, y / n, z / n)

    @property
    def placed_quat(self) -> np.ndarray:
        """float64 [4], (w, x, y, z): the object as placed, the yaw about Z after the shape's
        own frame."""
        yaw = np.array([math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2)])
        own = self.own_quat
        if own == (1.0, 0.0, 0.0, 0.0):
            return yaw
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, yaw, np.array(own))
        return out

    @functools.cached_property
    def rest_quat(self) -> np.ndarray:
        """float64 [4], (w, x, y, z), read-only: the object's rotation at rest on the table. A
        primitive rests as placed (``placed_quat``); a mesh as it comes to rest from there,
        which for a mesh placed on a point or an edge is after it topples (scene.settled_quat;
        docs/DESIGN.md "Object model")."""
        if self.shape == MESH and self.solid:
            from .scene import settled_quat  # (the scene module builds on this one)

            q = settled_quat(self)
        else:
            q = self.placed_quat
        q.setflags(write=False)  # cached, shared by threads
        return q

    def lowest_below_centre(self, quat: np.ndarray) -> float:
        """m: how far the mesh form's lowest hull vertex lies below its centre when turned by
        ``quat`` (w, x, y, z)."""
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=np.float64))
        up = r.reshape(3, 3)[2]  # the world z component of each of the shape's own axes
        return -min(float((h @ up).min()) for h in self.hull_points())


def _check_number(name: str, v: object, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise InvalidObjectError(f"{name} must be a number in [{lo}, {hi}], got {v!r}")
    if not (math.isfinite(float(v)) and lo <= float(v) <= hi):
        raise InvalidObjectError(f"{name} must be a finite number in [{lo}, {hi}], got {v!r}")


def _numbers(name: str, v: object, n: int, lo: float, hi: float) -> tuple[float, ...]:
    """``v`` as a tuple of ``n`` floats, each within [lo, hi]."""
    if not isinstance(v, (tuple, list, np.ndarray)) or len(v) != n:
        raise InvalidObjectError(f"{name} must be {n} numbers, got {v!r}")
    for k, x in enumerate(v):
        _check_number(f"{name}[{k}]", x, lo, hi)
    return tuple(float(x) for x in v)


def add_object(
    world: mujoco.MjsBody,
    obj: ObjectSpec,
    spec: mujoco.MjSpec | None = None,
    pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> mujoco.MjsBody:
    """A free body named ``object`` resting on the table (``pose``: at this position and
    (w, x, y, z) rotation instead): one geom ``object``, or for a mesh one mesh geom per hull
    (``object``, ``object_1``, ...; their meshes in ``spec``), contiguous ids under the body
    (scene.Scene.object_ngeom)."""
    pos, quat = pose if pose is not None else (obj.rest_pos, obj.rest_quat)
    body = world.add_body(name="object", pos=list(pos), quat=list(quat))
    body.add_freejoint(name="object")
    if obj.shape == MESH:
        if spec is None:
            raise InvalidObjectError("a mesh object needs the MjSpec its hull meshes go into")
        for k, hull in enumerate(obj.hull_points()):
            name = "object" if k == 0 else f"object_{k}"
            spec.add_mesh(name=f"{name}_hull", uservert=hull.astype(np.float64).reshape(-1).tolist())
            _add_object_geom(body, obj, name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_hull")
        return body
    _add_object_geom(body, obj, "object", type=obj.geom_type, size=obj.geom_size)
    return body


def _add_object_geom(body: mujoco.MjsBody, obj: ObjectSpec, name: str, **shape: Any) -> None:
    body.add_geom(
        name=name,
        **shape,
        density=DENSITY_KG_M3,
        friction=list(FRICTION),
        condim=OBJECT_CONDIM,
        priority=OBJECT_PRIORITY,
        solref=list(CONTACT_SOLREF),
        solimp=list(CONTACT_SOLIMP),
        contype=OBJECT_CONTYPE if obj.solid else 0,
        conaffinity=OBJECT_CONAFFINITY if obj.solid else 0,
        rgba=[0.25, 0.55, 0.85, 1.0 if obj.solid else 0.3],
    )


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
