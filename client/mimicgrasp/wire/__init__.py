"""The wire contract of the grasp service: request and response models, pydantic only.

The server validates with these models and the client SDK builds and parses with them, so
both sides share one definition. Limits mirror the simulation core's (a server test keeps
them equal); units and frames are documented in docs/API.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

SHAPES = ("sphere", "cube", "cylinder")  # the paper's form: sized by lambda (scale)
# Sized forms and the size fields each takes, all of them and no other (docs/API.md "Objects").
SIZE_FIELDS: dict[str, tuple[str, ...]] = {
    "box": ("size",),
    "sphere": ("radius",),
    "cylinder": ("radius", "height"),
    "capsule": ("radius", "height"),
    "ellipsoid": ("size",),
}
ALL_SHAPES = (*SHAPES, *(s for s in SIZE_FIELDS if s not in SHAPES))
EXTENT_MIN_M, EXTENT_MAX_M = 0.015, 0.25  # every full extent of a sized object, metres
UNIT_QUAT_TOLERANCE = 1e-6
SCALE_MIN, SCALE_MAX = 0.25, 1.5
FINGER_SCALE_MIN, FINGER_SCALE_MAX = 0.6, 1.5
MAX_OFFSET_M = 0.10
FPS_MIN, FPS_MAX, FPS_DEFAULT = 10, 120, 30
SEED_MAX = 2**31 - 1
APPROACHES = ("auto", "top", "side")  # docs/API.md "Approaches"
CANDIDATES_MIN, CANDIDATES_MAX = 1, 8
# Rollouts a request may take while none of its approaches holds (docs/API.md "Approaches"):
# by default every approach the planner has, up to the bound.
ATTEMPTS_DEFAULT = CANDIDATES_MAX
POLICY_NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"
# Uploaded meshes (docs/API.md "Meshes"): the id POST /objects answers, the media types it
# reads, and the up axes a file may have.
MESH_ID_PATTERN = r"^[0-9a-f]{32}$"
MESH_MEDIA_TYPES = ("model/gltf-binary", "model/obj", "model/stl")
UP_AXES = ("y", "z")
# The problem type of a grasp or GET /objects/{id} naming a mesh this replica does not hold.
UNKNOWN_OBJECT_PROBLEM = "urn:mimicgrasp:problem:unknown-object"
FINGERS = ("thumb", "index", "middle", "ring", "little")

_STRICT = ConfigDict(extra="forbid", strict=True, frozen=True)

Scale = Annotated[float, Field(ge=SCALE_MIN, le=SCALE_MAX, allow_inf_nan=False)]
FingerScale = Annotated[float, Field(ge=FINGER_SCALE_MIN, le=FINGER_SCALE_MAX, allow_inf_nan=False)]
Offset = Annotated[float, Field(ge=-MAX_OFFSET_M, le=MAX_OFFSET_M, allow_inf_nan=False)]
Extent = Annotated[float, Field(ge=EXTENT_MIN_M, le=EXTENT_MAX_M, allow_inf_nan=False)]
Radius = Annotated[float, Field(ge=EXTENT_MIN_M / 2, le=EXTENT_MAX_M / 2, allow_inf_nan=False)]
QuatPart = Annotated[
    float, Field(ge=-1.0 - UNIT_QUAT_TOLERANCE, le=1.0 + UNIT_QUAT_TOLERANCE, allow_inf_nan=False)
]


def _lax_float(v: object) -> object:
    """Strict mode refuses ints for floats; JSON writers often drop '.0', so accept them
    (never booleans, which JSON keeps distinct)."""
    if isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    return v


def _integral(v: object) -> object:
    """JSON has one number type and JSON Schema counts 1.0 as an integer: accept a float
    with no fractional part where an integer belongs (never a boolean, never 1.5)."""
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


Integral = Annotated[int, BeforeValidator(_integral)]


_EXTENTS = f"each in [{EXTENT_MIN_M}, {EXTENT_MAX_M}] m"


class ObjectRequest(BaseModel):
    """The object, in one of its forms (docs/API.md "Objects"): the paper's ``shape`` sphere,
    cube or cylinder with ``scale`` (lambda); or a sized primitive: ``box`` or ``ellipsoid``
    with ``size``, ``sphere`` with ``radius``, ``cylinder`` or ``capsule`` with ``radius`` and
    ``height``; or an uploaded ``mesh`` (its id) with an optional ``scale`` multiplier. Any
    form takes ``orientation``, ``position`` and ``yaw``; it rests on the table."""

    model_config = _STRICT

    shape: Literal["sphere", "cube", "cylinder", "box", "capsule", "ellipsoid"] | None = Field(
        None,
        description="Object primitive (or give mesh). sphere, cube, cylinder with scale: the paper's form.",
    )
    mesh: str | None = Field(
        None,
        pattern=MESH_ID_PATTERN,
        description="An uploaded mesh: the id POST /objects answered (instead of shape).",
    )
    scale: Scale | None = Field(
        None,
        description=f"The paper's lambda, in [{SCALE_MIN}, {SCALE_MAX}] (sphere, cube, cylinder); for a "
        "mesh, a multiplier of its uploaded size (default 1).",
    )
    size: tuple[Extent, Extent, Extent] | None = Field(
        None, description=f"box, ellipsoid: full extents (x, y, z) in the object's own frame, {_EXTENTS}."
    )
    radius: Radius | None = Field(
        None, description=f"sphere, cylinder, capsule: metres; the diameter {_EXTENTS[5:]}."
    )
    height: Extent | None = Field(
        None, description=f"cylinder, capsule: end-to-end length along the own z axis, {_EXTENTS[5:]}."
    )
    orientation: tuple[QuatPart, QuatPart, QuatPart, QuatPart] | None = Field(
        None,
        description=(
            "(x, y, z, w), a unit quaternion (length within 1e-6 of 1, stored normalised), world frame, "
            "of the object's own frame; identity: a box's z, a cylinder's or capsule's axis up. Omitted: "
            "identity, except the paper's cylinder, which lies along x (across the palm)."
        ),
    )
    position: tuple[Offset, Offset] = Field(
        (0.0, 0.0), description="Object centre on the table (x, y), metres, world frame."
    )
    yaw: float = Field(
        0.0, ge=-math.pi, le=math.pi, allow_inf_nan=False, description="Rotation about up, rad."
    )

    @field_validator("scale", "radius", "height", "yaw", mode="before")
    @classmethod
    def _floats(cls, v: object) -> object:
        return _lax_float(v)

    @field_validator("position", "size", "orientation", mode="before")
    @classmethod
    def _pair(cls, v: object) -> object:
        return tuple(_lax_float(x) for x in v) if isinstance(v, list | tuple) else v

    @field_validator("orientation")
    @classmethod
    def _unit(cls, v: tuple[float, float, float, float] | None) -> tuple[float, float, float, float] | None:
        if v is None:
            return v
        norm = math.sqrt(sum(x * x for x in v))
        if abs(norm - 1.0) > UNIT_QUAT_TOLERANCE:
            raise ValueError(
                f"expected a unit quaternion [x, y, z, w] (length within {UNIT_QUAT_TOLERANCE} of 1), "
                f"got length {norm:.9g}"
            )
        x, y, z, w = (c / norm for c in v)
        return (x, y, z, w)

    @model_validator(mode="after")
    def _one_form(self) -> ObjectRequest:
        given = [f for f in ("size", "radius", "height") if getattr(self, f) is not None]
        if (self.shape is None) == (self.mesh is None):
            raise ValueError("give exactly one of shape (a primitive) or mesh (an uploaded mesh's id)")
        if self.mesh is not None:
            if given:
                raise ValueError(f"a mesh is sized by its upload and scale, not {', '.join(given)}")
            return self
        sized = SIZE_FIELDS.get(self.shape or "")
        if not given:
            if self.scale is None:
                forms = (["scale"] if self.shape in SHAPES else []) + ([" and ".join(sized)] if sized else [])
                raise ValueError(f"shape {self.shape!r} needs {' or '.join(forms)}; got none")
            return self
        if sized is None:
            raise ValueError(
                f"shape {self.shape!r} takes scale, not {', '.join(given)}; a sized cube is a 'box'"
            )
        need = sized
        if self.scale is not None:
            raise ValueError(
                f"scale (lambda) is the paper's form: give scale or {' and '.join(need)} for shape "
                f"{self.shape!r}, not both"
            )
        for f in given:  # an extra field first: it says more than a missing one
            if f not in need:
                raise ValueError(f"shape {self.shape!r} takes {' and '.join(need)}, not {f}")
        for f in need:
            if f not in given:
                raise ValueError(f"shape {self.shape!r} needs {' and '.join(need)}; {f} is missing")
        r, h = self.radius, self.height
        if self.shape == "capsule" and r is not None and h is not None and not h > 2.0 * r:
            raise ValueError(
                f"height of a capsule (end to end) must exceed 2 * radius = {2.0 * r!r}, got {h!r}"
            )
        return self


class HandRequest(BaseModel):
    """Finger length scales: one number, 5 (thumb to little finger) or 5 lists of 3
    (proximal, middle, distal segment)."""

    model_config = _STRICT

    finger_scale: (
        FingerScale
        | Annotated[list[FingerScale], Field(min_length=5, max_length=5)]
        | Annotated[
            list[Annotated[list[FingerScale], Field(min_length=3, max_length=3)]],
            Field(min_length=5, max_length=5),
        ]
    ) = Field(1.0, description=f"Each in [{FINGER_SCALE_MIN}, {FINGER_SCALE_MAX}].")
    side: Literal["right", "left"] = Field(
        "right", description="Which hand; a left hand's grasp is the mirror image (world x -> -x)."
    )

    @field_validator("finger_scale", mode="before")
    @classmethod
    def _floats(cls, v: object) -> object:
        if isinstance(v, list):
            return [[_lax_float(y) for y in x] if isinstance(x, list) else _lax_float(x) for x in v]
        return _lax_float(v)


class GraspRequest(BaseModel):
    """POST /grasp body. Only ``object`` is required."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        frozen=True,
        json_schema_extra={
            "examples": [
                {"object": {"shape": "sphere", "scale": 0.75}},
                {"object": {"shape": "box", "size": [0.05, 0.05, 0.12]}},
                {
                    "object": {
                        "shape": "cylinder",
                        "radius": 0.02,
                        "height": 0.18,
                        "orientation": [0.7071068, 0.0, 0.0, 0.7071068],
                    }
                },
                {
                    "object": {"shape": "cylinder", "scale": 1.0},
                    "hand": {"finger_scale": [1.0, 1.1, 1.1, 1.0, 0.9]},
                    "policy": "default",
                    "seed": 0,
                    "fps": 30,
                },
            ]
        },
    )

    object: ObjectRequest
    hand: HandRequest = HandRequest()
    policy: str = Field("default", pattern=POLICY_NAME_PATTERN, description="A name from GET /policies.")
    seed: Integral = Field(0, ge=0, le=SEED_MAX, description="Seed of the initial pose noise.")
    fps: Integral = Field(
        FPS_DEFAULT, ge=FPS_MIN, le=FPS_MAX, description="Output frame rate, frames per second."
    )
    include_reference: bool = Field(False, description="Also return the reference sequence (JSON).")
    skeleton: Literal["native", "mixamo", "webxr", "vrm"] = Field(
        "native",
        description="GLB bone names: ours, Mixamo's (mixamorigRightHandIndex1...), WebXR's hand "
        "joints (index-finger-phalanx-proximal...) or VRM 1.0's (rightIndexProximal...).",
    )
    root: Literal["world", "wrist"] = Field(
        "world",
        description="Clip root: the wrist moves through the world, or stays still and the object "
        "(and the table) move relative to the hand.",
    )
    approach: Literal["auto", "top", "side"] = Field(
        "auto",
        description="How the wrist reaches the object: from above, from the side, or the planner's "
        'choice (auto: from above for the paper\'s forms). docs/API.md "Approaches".',
    )
    candidates: Integral = Field(
        1,
        ge=CANDIDATES_MIN,
        le=CANDIDATES_MAX,
        description=f"Approaches to simulate, {CANDIDATES_MIN} to {CANDIDATES_MAX}: the planner's best "
        "K (fewer where fewer differ); the answer is the best by hold, then Sim, then penetration.",
    )
    attempts: Integral = Field(
        ATTEMPTS_DEFAULT,
        ge=CANDIDATES_MIN,
        le=CANDIDATES_MAX,
        description=f"Rollouts in all, {CANDIDATES_MIN} to {CANDIDATES_MAX}, while none holds: after the "
        "first `candidates`, the planner's next approaches are simulated one at a time until one "
        "holds (1: the planner's best alone).",
    )


class ObjectInfo(BaseModel):
    """POST /objects and GET /objects/{id}: the canonical mesh the upload became."""

    id: str = Field(description='The mesh\'s digest, the same on every replica; grasp it as {"mesh": id}.')
    extents: tuple[float, float, float] = Field(description="Full extents (x, y, z), metres, Z up.")
    vertices: int = Field(description="Vertices of the canonical (drawn) mesh.")
    faces: int = Field(description="Triangles of the canonical (drawn) mesh.")
    hulls: int = Field(description="Convex pieces the physics simulates (1: the mesh is convex).")
    watertight: bool = Field(
        description="The surface is closed (volume is then the mesh's, else its hull's)."
    )
    convex: bool
    volume: float = Field(description="m^3.")
    format: str = Field(description="glb, obj or stl: the format it was uploaded as.")
    up: str = Field(description="The file's up axis that was turned to Z (y or z).")
    size: float | None = Field(description="The longest extent asked for, metres; null: the file's units.")
    decimated_from: int | None = Field(
        None, description="The upload's triangles where there were more than the limit (then decimated)."
    )


class PolicyRef(BaseModel):
    name: str
    version: str
    sha256: str


class Frames(BaseModel):
    """Per-frame arrays; frame k is at ``time[k]`` seconds. See ``conventions``."""

    time: list[float]
    dof: list[list[float]] = Field(description="n x 20, radians, dof_names order.")
    euler: list[list[list[float]]] = Field(description="n x 15 x 3 (r_X, r_Y, r_Z), radians, R = Rz @ Rx.")
    joint_quat: list[list[list[float]]] = Field(description="n x 15 x 4 local rotations (x, y, z, w).")
    wrist_pos: list[list[float]] = Field(description="n x 3, metres, world frame.")
    wrist_quat: list[list[float]] = Field(description="n x 4 (x, y, z, w), world frame.")
    object_pos: list[list[float]] = Field(description="n x 3, metres, world frame.")
    object_quat: list[list[float]] = Field(description="n x 4 (x, y, z, w), world frame.")


class ReferenceFrames(BaseModel):
    time: list[float]
    dof: list[list[float]]


class Metrics(BaseModel):
    sim: float = Field(description="Naturalness, eq. 15 of the paper, fraction 0..1.")
    eta: float = Field(
        description=(
            "Centroid offset ratio, eq. 16, fraction of the object's characteristic size (the "
            "middle of its three extents: sphere and cylinder diameter, cube edge)."
        )
    )
    eta_m_per_lambda: float | None = Field(
        None,
        description="The paper's own unit: the centroid offset in metres over lambda; the paper's form only.",
    )
    contact_time: float | None = Field(
        description=(
            "t', s: the first moment all five fingertips touch the object at once, where eta is "
            "read. null when that never happens: every pinch (thumb and index only) and a wrap "
            "that keeps a finger off; eta is then read at the end of closing (fingertip_contacts "
            "says which fingers touched)."
        )
    )
    hold_success: bool
    slip_mm: float
    lift_mm: float
    max_penetration_mm: float
    fingertip_contacts: dict[str, float] = Field(
        description="Per finger, fraction of post-closing frames touching."
    )


class ApproachInfo(BaseModel):
    """The approach a grasp used (docs/API.md "Approaches"), in the request's hand's frame."""

    kind: Literal["top", "side"]
    preshape: Literal["pinch", "wrap"] = Field(description="The fingers' pre-shape, from the closing width.")
    azimuth: float = Field(description="rad about world Z from +X: where the hand comes from (top: 0).")
    roll: float = Field(description="rad: top, the turn about the vertical; side, hand X from world +Z.")
    direction: list[float] = Field(description="Unit world vector, the approach's start to the grasp pose.")
    grasp_pos: list[float] = Field(description="m, world: the wrist (palm origin) at the grasp pose.")
    wrist_quat: list[float] = Field(description="(x, y, z, w), world: the wrist's fixed orientation.")
    seat: Literal["wrap", "palm"] = Field(
        "wrap", description="A wrap's object at the wrap's depth, or (from the side) against the palm."
    )
    nudge: list[float] = Field(
        default_factory=lambda: [0.0, 0.0],
        description="m, hand X and Y: how far the object's seat was moved from the planner's (the physics"
        " check's nudged seats; 0, 0 for the planner's own).",
    )
    score: float = Field(description="The planner's geometric cost (lower ranks first).")


class Candidate(BaseModel):
    approach: ApproachInfo
    metrics: Metrics


class Conventions(BaseModel):
    units: str = "metres, radians, seconds"
    world_frame: str = "right-handed, Z up, the table top is z = 0 (the GLB converts to glTF's Y up)"
    hand_frame: str = "X radial (toward the thumb), Y distal, Z palmar"
    euler: str = "per joint (r_X, r_Y, r_Z); R = Rz(r_Z) @ Rx(r_X); r_Y is always 0 (locked)"
    quaternion: str = "(x, y, z, w), unit, hemisphere-continuous over time"


class GraspResponse(BaseModel):
    policy: PolicyRef
    seed: int
    fps: int
    request: GraspRequest
    conventions: Conventions = Conventions()
    joint_names: list[str]
    dof_names: list[str]
    frames: Frames
    metrics: Metrics
    approach: ApproachInfo | None = Field(None, description="The approach of this answer (the chosen one).")
    candidates: list[Candidate] = Field(
        default_factory=list,
        description="Every approach simulated, in the planner's order, with its metrics.",
    )
    reference: ReferenceFrames | None = None


class PolicyInfo(BaseModel):
    name: str
    version: str
    sha256: str
    metadata: dict[str, str]
    card: str | None = Field(None, description="The model card (markdown), with its evaluation results.")


class PolicyList(BaseModel):
    policies: list[PolicyInfo]


def _safe(value: object) -> object:
    """Error details never echo raw input verbatim: a NaN in it would not even serialise, nor
    would an integer past 64 bits (JSON allows it; the server's encoder does not)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, int) and not -(2**63) <= value < 2**64:
        return str(value)
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return repr(value)[:200]


def describe_errors(errors: Sequence[Mapping[str, Any]]) -> tuple[str, list[dict[str, object]]]:
    """pydantic errors -> (the problem's detail, its ``errors`` list). The server answers
    with it and the SDK raises with it before any I/O: one message, both sides."""
    items: list[dict[str, object]] = []
    for e in errors:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
        items.append({"field": loc, "message": e.get("msg", ""), "value": _safe(e.get("input"))})
    detail = "; ".join(f"{x['field']}: {x['message']} (got {x['value']!r})" for x in items[:5])
    return detail, items


class Problem(BaseModel):
    """RFC 9457 problem details: the body of every error."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[dict[str, object]] | None = None
