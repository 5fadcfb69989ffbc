"""Approaches that reach the object: candidate wrist poses from the object's geometry, the
hand's reach and the table, ranked by a geometric score (docs/DESIGN.md "Approaches").

An ``Approach`` is the mount's orientation (the palm facing the object), the palm origin at
the grasp pose, the approach direction (the start is the grasp pose backed off along it by
``wrist.APPROACH_HEIGHT_M``) and the pre-shape; the lift is always world +Z. The mount's
slide joints stay world-aligned whatever its orientation (``scene.build_spec``), so the
scripted path is a world displacement: along the approach direction, then up.

Frames: the hand frame is hand.py's (X radial, Y distal, Z palmar); the mount's rotation
maps it to the world. ``top``: hand Z = world -Z, turned about the vertical by ``roll`` (0:
today's palm-down pose, hand X = world -X). ``side``: hand Z horizontal, pointing from the
hand's start at ``azimuth`` (the direction from the object's centre to the start, about world
Z from +X) toward the object; ``roll`` the angle of hand X from world +Z (0: thumb up).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Literal, get_args

import mujoco
import numpy as np

from .hand import PALM_HALF, HandSpec, add_hand
from .joints import DOF_NAMES
from .objects import SIZE_AT_UNIT_SCALE, ObjectSpec
from .reference import load_default_reference
from .wrist import (
    APPROACH_HEIGHT_M,
    GRASP_BACKOFF_RADII,
    GRASP_X_M,
    MCP_LINE_Y_M,
    PALM_CLEARANCE_M,
    PALM_DOWN_QUAT,
    PINCH_BELOW_SCALE,
    WRAP_RADIUS_M,
    finger_reach,
    pinch_point,
    wrap_centre_depth,
    wrist_grasp_pos,
)

ApproachKind = Literal["auto", "top", "side"]
APPROACH_KINDS: tuple[str, ...] = get_args(ApproachKind)
CANDIDATES_MIN, CANDIDATES_MAX = 1, 8
# Rollouts of the planner's approaches, in its order, while none holds clean
# (rollout.until_held; docs/DESIGN.md "Approaches": the planner's first choice is not always
# the one that holds), then its nudged seats from above (``candidates``), up to the bound.
ATTEMPTS_DEFAULT = CANDIDATES_MAX

N_AZIMUTHS = 8  # side approaches every 45 degrees for an object round about the vertical
FIRST_AZIMUTH = -math.pi / 2  # the hand coming from -Y, the side the reference hand reaches from
# A principal axis steers the roll when its projection on the palm's plane is at least this
# long (it lies within 60 degrees of that plane).
AXIS_MIN_PROJECTION = 0.5
# Score weights (dimensionless; lower is better; docs/DESIGN.md "Approaches").
W_ACROSS = 1.0  # the object's longest extent should lie across the palm (hand X)
W_DEPTH = 1.0  # its extent along the approach past the wrap's span is out of the fingers' reach
W_FIT = 0.25  # its width along the fingers against the pre-shape's design width
W_ALIGN = 1.0  # the palm and hand X along the object's principal axes (square to a face)
SIDE_COST = 0.05  # the shipped policies learnt from above; a side grasp holds by friction
# A box standing on a face, both horizontal widths at least this share of the wrap's design
# width (2 WRAP_RADIUS_M finger_reach: 7.5 cm for the standard hand), is grasped from above
# over its edges (over_edge_rolls); square to its faces is offered after those, this much
# worse (its fingers often stop on a face wider than their curl, but not always).
OVER_EDGE_SPAN = 0.9
SQUARE_OVER_EDGE_COST = 0.05
_AXIS_SNAP = 1e-6  # a principal axis this close to horizontal is horizontal
# A side approach rises until the reference's motion keeps every hand geom this far above
# the table, but the palm's centre line may rise at most to this far below the object's top.
SIDE_MIN_GRIP_M = 0.005
# From the side the table does not bound the depth: a wrap is also tried with the object
# against the palm; ranked after the wrap's depth (today's rule) among equal scores.
SEATS: tuple[Literal["wrap", "palm"], ...] = ("wrap", "palm")
# The physics check's last resort (``candidates``; docs/DESIGN.md "Approaches", nudges): each
# approach from above once more with the object's seat moved this far in the palm's plane, in
# this order of hand (X, Y) directions: towards the fingertips, the little finger, the wrist,
# the thumb. Where the object sits in the hand decides whether fingers of other lengths close
# on it, and no fixed seat suits every hand.
NUDGE_M = 0.01
NUDGE_DIRECTIONS: tuple[tuple[float, float], ...] = ((0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (1.0, 0.0))
TABLE_PROBE_STRIDE = 10  # reference frames probed for the table: every 10th and the last
_SNAP = 1e-9


@dataclass(frozen=True)
class Approach:
    """One approach (module doc). ``quat``: (w, x, y, z), hand frame to world. ``grasp_pos``:
    world m, the palm origin at the grasp pose. ``direction``: unit, world, start to grasp.
    ``azimuth``, ``roll``: rad (module doc); a top approach's azimuth is 0. ``score``: the
    geometric cost it was ranked by (lower is better). ``seat``: a wrap's object centre at
    the wrap's depth (``wrist.wrap_centre_depth``) or, from the side only, against the palm
    (its half extent along the approach plus the clearance); a pinch's is the pinch point.
    ``nudge``: hand (X, Y) m, how far the object's seat is moved from that (``candidates``)."""

    kind: Literal["top", "side"]
    preshape: Literal["pinch", "wrap"]
    quat: tuple[float, ...]
    grasp_pos: tuple[float, ...]
    direction: tuple[float, ...]
    azimuth: float = 0.0
    roll: float = 0.0
    score: float = 0.0
    distance: float = APPROACH_HEIGHT_M
    seat: Literal["wrap", "palm"] = "wrap"
    nudge: tuple[float, float] = (0.0, 0.0)

    @property
    def legacy(self) -> bool:
        """Today's scripted approach (palm down, world-aligned): scenes and wrist paths take
        its exact historical code path."""
        return self.kind == "top" and self.quat == PALM_DOWN_QUAT and self.direction == (0.0, 0.0, -1.0)

    @property
    def start(self) -> np.ndarray:
        """float64 [3], world m: the palm origin at phase 0."""
        if self.legacy:
            return np.array(self.grasp_pos) + np.array([0.0, 0.0, self.distance])
        return np.array(self.grasp_pos) - self.distance * np.array(self.direction)

    @property
    def rotation(self) -> np.ndarray:
        """float64 [3, 3]: columns hand X, Y, Z in the world."""
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, np.array(self.quat))
        return r.reshape(3, 3)

    def as_dict(self) -> dict[str, object]:
        """The wire's form (docs/API.md "Approaches"): quaternion as (x, y, z, w)."""
        w, x, y, z = self.quat
        return {
            "kind": self.kind,
            "preshape": self.preshape,
            "azimuth": round(self.azimuth, 6) + 0.0,
            "roll": round(self.roll, 6) + 0.0,
            "direction": [round(v, 6) + 0.0 for v in self.direction],
            "grasp_pos": [round(v, 6) + 0.0 for v in self.grasp_pos],
            "wrist_quat": [round(v, 6) + 0.0 for v in (x, y, z, w)],
            "seat": self.seat,
            "nudge": [round(v, 6) + 0.0 for v in self.nudge],
            "score": round(self.score, 6),
        }


def top(obj: ObjectSpec, hand: HandSpec) -> Approach:
    """The approach from above: today's, palm down and world-aligned (wrist.py), bit for bit;
    a large box over its edges (``over_edge_rolls``), turned by the roll nearest today's."""
    over = over_edge_rolls(obj, hand)
    roll = min(over, key=abs) if over else 0.0
    if roll != 0.0:  # (at roll 0 the rule's pose is today's)
        return _from_above(obj, hand, roll)
    pre: Literal["pinch", "wrap"] = "pinch" if obj.size_factor < PINCH_BELOW_SCALE else "wrap"
    pos = wrist_grasp_pos(obj, hand)
    return Approach("top", pre, PALM_DOWN_QUAT, _floats(pos), (0.0, 0.0, -1.0))


_DOWN = np.array([0.0, 0.0, -1.0])


def _from_above(obj: ObjectSpec, hand: HandSpec, roll: float) -> Approach:
    """The approach from above at ``roll`` (module doc: hand X = -(cos, sin, 0)), the object
    where today's grasp holds it; from above the table never drops it."""
    x_h = np.array([-math.cos(roll), -math.sin(roll), 0.0])
    a = _general(obj, hand, "top", x_h, _DOWN, 0.0, roll, raise_for_table=False)
    if a is None:
        raise RuntimeError("an approach from above is never dropped for the table")
    return a


@functools.lru_cache(maxsize=256)
def over_edge_rolls(obj: ObjectSpec, hand: HandSpec) -> tuple[float, ...]:
    """The rolls from above that grasp a box over its vertical edges (the hand at 45 degrees
    to its faces), sorted; empty where the rule does not apply. A box standing on a face
    whose two horizontal widths are both at least ``OVER_EDGE_SPAN`` of the wrap's design
    width is not wrapped square to a face, which the fingers cannot curl round, but across
    its diagonal, the fingertips on two faces either side of an edge (docs/DESIGN.md
    "Approaches")."""
    if obj.geom_type != mujoco.mjtGeom.mjGEOM_BOX:
        return ()
    axes = _principal_axes(obj)
    flat = [a for a in axes if abs(a[2]) <= _AXIS_SNAP]
    if len(flat) != 2:  # not standing on a face
        return ()
    span = 2.0 * WRAP_RADIUS_M * finger_reach(hand)
    if min(2.0 * _support(obj, a) for a in flat) < OVER_EDGE_SPAN * span:
        return ()
    face = math.atan2(-flat[0][1], -flat[0][0])  # hand X along a face's normal: square
    rolls = {round(math.remainder(face + k * math.pi / 4, math.pi), 12) for k in (-1, 1)}
    return tuple(sorted(0.0 if abs(r) < _SNAP else r for r in rolls))


def plan(obj: ObjectSpec, hand: HandSpec, kind: str = "auto") -> tuple[Approach, ...]:
    """Every distinct reachable approach of ``kind`` ("auto": top and side), best first by
    (score, top before side, smaller |roll|, azimuth nearest ``FIRST_AZIMUTH``). May be empty
    for ``side`` (no side approach clears the table); never for ``top`` or ``auto``."""
    if kind not in APPROACH_KINDS:
        raise ValueError(f"approach must be one of {list(APPROACH_KINDS)}, got {kind!r}")
    return _plan(obj, hand, kind)


@functools.lru_cache(maxsize=256)
def candidates(obj: ObjectSpec, hand: HandSpec, kind: str = "auto") -> tuple[Approach, ...]:
    """The approaches the physics check tries (``rollout.until_held``), in its order: every one
    of ``plan``'s, then each of its approaches from above once more for each of
    ``NUDGE_DIRECTIONS``, the object's seat ``NUDGE_M`` that way (``nudged``). The trainer
    draws from ``plan`` alone (docs/DESIGN.md "Approaches")."""
    found = plan(obj, hand, kind)
    seats = [(NUDGE_M * dx, NUDGE_M * dy) for dx, dy in NUDGE_DIRECTIONS]
    return found + tuple(nudged(a, seat) for a in found if a.kind == "top" for seat in seats)


def nudged(a: Approach, seat: tuple[float, float]) -> Approach:
    """``a`` with the object's seat moved by ``seat`` (hand X, Y, m): the palm moves the other
    way in its own plane, so nothing else about the approach changes."""
    r = a.rotation
    pos = np.array(a.grasp_pos) - r[:, 0] * seat[0] - r[:, 1] * seat[1]
    nudge = (a.nudge[0] + seat[0], a.nudge[1] + seat[1])
    return replace(a, grasp_pos=_floats(pos), nudge=nudge)


@functools.lru_cache(maxsize=256)
def _plan(obj: ObjectSpec, hand: HandSpec, kind: str) -> tuple[Approach, ...]:
    found: list[Approach] = []
    if kind in ("auto", "top"):
        found += _top_candidates(obj, hand)
    if kind in ("auto", "side"):
        found += _side_candidates(obj, hand)
    found.sort(key=_rank)
    out: list[Approach] = []
    seen: set[tuple[object, ...]] = set()
    for a in found:
        sig = _signature(obj, a)
        if sig not in seen:
            seen.add(sig)
            out.append(a)
    return tuple(out)


def _rank(a: Approach) -> tuple[float, int, float, float, int]:
    turn = abs(math.remainder(a.azimuth - FIRST_AZIMUTH, 2 * math.pi)) if a.kind == "side" else 0.0
    kind = 0 if a.kind == "top" else 1
    return (round(a.score, 9), kind, round(abs(a.roll), 9), round(turn, 9), SEATS.index(a.seat))


def _signature(obj: ObjectSpec, a: Approach) -> tuple[object, ...]:
    """What the hand meets, in its own frame: the table's normal, the object's centre and its
    widths along the hand's axes; two approaches alike in these are one physically (every
    primitive is symmetric through its centre and about its own axes)."""
    r = a.rotation
    up = r.T @ np.array([0.0, 0.0, 1.0])
    centre = r.T @ (obj.rest_pos - np.array(a.grasp_pos))
    widths = [_support(obj, r[:, i]) for i in range(3)]
    vals = np.concatenate([up, centre, widths])
    return (a.kind, a.preshape, *(round(float(v), 6) + 0.0 for v in vals))


def _top_candidates(obj: ObjectSpec, hand: HandSpec) -> list[Approach]:
    # Rolls along the object's horizontal principal axes (hand X along one), the sign nearest
    # today's; none (a sphere, an upright cylinder): today's roll 0.
    rolls: set[float] = set()
    for axis in _principal_axes(obj):
        h = np.array([axis[0], axis[1], 0.0])
        if float(np.linalg.norm(h)) >= AXIS_MIN_PROJECTION:
            roll = math.remainder(math.atan2(-h[1], -h[0]), math.pi)  # hand X = -(cos, sin, 0)
            rolls.add(0.0 if abs(roll) < _SNAP else roll)
    rolls = rolls or {0.0}
    over = over_edge_rolls(obj, hand)
    square = [
        _scored(obj, hand, top(obj, hand) if r == 0.0 and not over else _from_above(obj, hand, r))
        for r in sorted(rolls)
    ]
    if not over:
        return square
    # A large box: over its edges first, each scored as the square pose it is turned from;
    # then square to its faces, which the physics check tries when no diagonal holds clean.
    found = [_from_above(obj, hand, r) for r in over]
    edges = [_scored(obj, hand, a, _turned(a.rotation, math.pi / 4)) for a in found]
    return edges + [replace(a, score=a.score + SQUARE_OVER_EDGE_COST) for a in square]


def _turned(r: np.ndarray, angle: float) -> np.ndarray:
    """Rotation ``r`` turned by ``angle`` about world Z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ r


def _side_candidates(obj: ObjectSpec, hand: HandSpec) -> list[Approach]:
    # Square to the object's horizontal principal axes (the palm facing a face or the side
    # of a lying axis); an object round about the vertical looks the same from every side.
    azimuths: set[float] = set()
    for axis in _principal_axes(obj):
        if math.hypot(axis[0], axis[1]) >= AXIS_MIN_PROJECTION:
            base = math.atan2(axis[1], axis[0])
            azimuths |= {math.remainder(base + k * math.pi / 2, 2 * math.pi) for k in range(4)}
    if not azimuths:
        step = 2 * math.pi / N_AZIMUTHS
        azimuths = {math.remainder(FIRST_AZIMUTH + k * step, 2 * math.pi) for k in range(N_AZIMUTHS)}
    up = np.array([0.0, 0.0, 1.0])
    out = []
    for az in sorted({round(v, 12) for v in azimuths}):
        z_h = -np.array([math.cos(az), math.sin(az), 0.0])
        rolls: list[np.ndarray] = [up]
        for axis in _principal_axes(obj):
            p = axis - (axis @ z_h) * z_h
            n = float(np.linalg.norm(p))
            if n >= AXIS_MIN_PROJECTION:
                p = p / n
                if p[2] < -_SNAP or (abs(p[2]) <= _SNAP and _cross(z_h, p)[2] < 0):
                    p = -p  # thumb up, or fingers up when the axis is horizontal
                rolls.append(p)
        for x_h in rolls:
            roll = math.atan2(float(_cross(up, x_h) @ z_h), float(x_h @ up))
            roll = 0.0 if abs(roll) < _SNAP else roll
            for seat in SEATS:
                a = _general(obj, hand, "side", x_h, z_h, az, roll, raise_for_table=True, seat=seat)
                if a is not None:
                    out.append(_scored(obj, hand, a))
    return out


def _general(
    obj: ObjectSpec,
    hand: HandSpec,
    kind: Literal["top", "side"],
    x_h: np.ndarray,
    z_h: np.ndarray,
    azimuth: float,
    roll: float,
    *,
    raise_for_table: bool,
    seat: Literal["wrap", "palm"] = "wrap",
) -> Approach | None:
    """The approach with hand X ``x_h`` and hand Z (the approach direction) ``z_h``, the
    object placed in the hand as wrist.grasp_centre places it from above; None where the
    hand cannot clear the table."""
    x_h = x_h / np.linalg.norm(x_h)
    r = np.column_stack([x_h, _cross(z_h, x_h), z_h])
    half_along = _support(obj, z_h)
    pre = _preshape(obj, 2.0 * _support(obj, r[:, 1]))
    if pre == "pinch":
        px, py, pz, lowest = pinch_point(hand)
        centre_h = np.array([px, py, max(pz, lowest + PALM_CLEARANCE_M - half_along)])
    else:
        least = wrap_centre_depth(hand) if seat == "wrap" else 0.0
        depth = max(half_along + PALM_CLEARANCE_M, least)
        centre_h = np.array(
            [GRASP_X_M, MCP_LINE_Y_M - GRASP_BACKOFF_RADII * obj.size / 2.0, depth + PALM_HALF[2]]
        )
    palm = obj.rest_pos - r @ centre_h
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.ravel())
    quat = _floats(q)
    if raise_for_table:
        lift = PALM_CLEARANCE_M - lowest_hand_point(hand, quat, _floats(palm))
        if lift > 0.0:
            if lift > max(0.0, obj.half_height - SIDE_MIN_GRIP_M):
                return None
            palm = palm + np.array([0.0, 0.0, lift])
    return Approach(kind, pre, quat, _floats(palm), _floats(z_h), azimuth, roll, seat=seat)


def _scored(obj: ObjectSpec, hand: HandSpec, a: Approach, r: np.ndarray | None = None) -> Approach:
    """``a`` with its score (docs/DESIGN.md "Approaches"), measured at rotation ``r`` (None:
    its own; a box over its edges is scored as the square pose it was turned from)."""
    r = a.rotation if r is None else r
    e_x, e_y, e_z = (2.0 * _support(obj, r[:, i]) for i in range(3))
    span = 2.0 * WRAP_RADIUS_M * finger_reach(hand)  # the wrap's design width, 7.5 cm
    across = max(0.0, max(e_y, e_z) - e_x) / max(e_x, e_y, e_z)
    align = _misalignment(obj, r)
    depth = max(0.0, e_z - span) / span
    design = span if a.preshape == "wrap" else PINCH_BELOW_SCALE * SIZE_AT_UNIT_SCALE["sphere"]
    fit = abs(math.log(e_y / design))
    score = W_ACROSS * across + W_DEPTH * depth + W_FIT * fit + W_ALIGN * align
    score += SIDE_COST if a.kind == "side" else 0.0
    return replace(a, score=score)


def _misalignment(obj: ObjectSpec, r: np.ndarray) -> float:
    """0 when the hand's X (across the palm) and Z (the approach) each lie along a principal
    axis of a box or ellipsoid, or a cylinder's or capsule's axis lies along one of them;
    else the angle off, over 90 degrees, per hand axis; 0 for a sphere."""
    axes = _principal_axes(obj)
    if not axes:
        return 0.0
    cos = np.abs(np.array(axes) @ r[:, [0, 2]])  # [axes, (hand X, hand Z)]
    angle = np.arccos(np.clip(cos, 0.0, 1.0)) / (math.pi / 2)  # 0 along, 1 square to it
    if len(axes) == 1:
        return float(angle.min())
    return float(np.sum(angle.min(axis=0)))


def _preshape(obj: ObjectSpec, closing_width: float) -> Literal["pinch", "wrap"]:
    """Pinch below ``PINCH_BELOW_SCALE`` of the size factor of the width the fingers close
    across (the object's extent along hand Y): ``size_factor`` scaled by that width over the
    characteristic size, which for the paper's forms from above is ``size_factor`` itself."""
    ratio = closing_width / obj.size
    factor = obj.size_factor if abs(ratio - 1.0) < _SNAP else obj.size_factor * ratio
    return "pinch" if factor < PINCH_BELOW_SCALE else "wrap"


@functools.lru_cache(maxsize=256)
def _own_axes(obj: ObjectSpec) -> np.ndarray:
    """float [3, 3], read-only: columns the object's own x, y, z axes in the world at rest."""
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(obj.rest_quat, dtype=np.float64))
    r.setflags(write=False)  # cached, shared by threads
    return r.reshape(3, 3)


@functools.lru_cache(maxsize=64)
def _hull_cloud(obj: ObjectSpec) -> np.ndarray:
    """float [k, 3] m, read-only: every hull point of a mesh form, in its own frame (the
    planner reads its support along tens of directions)."""
    points = np.concatenate(obj.hull_points())
    points.setflags(write=False)
    return points


def _principal_axes(obj: ObjectSpec) -> list[np.ndarray]:
    """The axes the roll may follow: a box's and an ellipsoid's three, a cylinder's or
    capsule's own z (its others are arbitrary), none for a sphere; a mesh's own three where
    one of them is vertical at rest, else ``_resting_axes``."""
    axes = _own_axes(obj)
    if obj.geom_type == mujoco.mjtGeom.mjGEOM_MESH:
        if np.abs(axes[2]).max() >= _VERTICAL_COS:
            return [axes[:, i] for i in range(3)]
        return list(_resting_axes(obj))
    if obj.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
        return []
    if obj.geom_type in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        return [axes[:, 2]]
    return [axes[:, i] for i in range(3)]


# A mesh's own axis this close to the vertical (cosine) stands it as a primitive stands.
_VERTICAL_COS = math.cos(math.radians(1.0))


@functools.lru_cache(maxsize=64)
def _resting_axes(obj: ObjectSpec) -> tuple[np.ndarray, ...]:
    """A mesh that came to rest turned off its own axes (objects.ObjectSpec.rest_quat: it
    toppled onto a face of its hulls): the vertical and the principal axes of its hull
    points' footprint on the table (the horizontal directions of their largest and least
    spread), which are what a hand reaching it from above or the side squares to."""
    points = _hull_cloud(obj) @ _own_axes(obj).T  # [k, 3], the world frame at rest
    flat = points[:, :2] - points[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(flat.T @ flat)
    out = [np.array([v[0], v[1], 0.0]) for v in vectors.T[::-1]] + [np.array([0.0, 0.0, 1.0])]
    for a in out:
        a.setflags(write=False)  # cached, shared by threads
    return tuple(out)


def _support(obj: ObjectSpec, n: np.ndarray) -> float:
    """m: the object's half extent along the unit world direction ``n`` (its support
    function; every primitive is symmetric through its centre, as objects.half_height; a
    mesh, centred on its bounding box, by half its hulls' extent along n)."""
    u = _own_axes(obj).T @ n
    t = obj.geom_type
    if t == mujoco.mjtGeom.mjGEOM_MESH:  # half the extent of its hulls' points along n
        along = _hull_cloud(obj) @ u
        return float(along.max() - along.min()) / 2.0
    g = obj.geom_size
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(g[0])
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return float(np.sum(np.abs(u) * g))
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return float(np.linalg.norm(u * np.array(g)))
    axial = abs(float(u[2])) * g[1]
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return axial + g[0]
    return axial + g[0] * math.sqrt(max(0.0, 1.0 - float(u[2]) ** 2))


@functools.lru_cache(maxsize=16)
def _probe(hand: HandSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The hand's geoms over the default reference's poses (every ``TABLE_PROBE_STRIDE``-th
    frame and the last), in the hand frame, by forward kinematics of the hand alone: centres
    [F, G, 3], the rotations' columns [F, G, 3 (column), 3 (component)] (each geom's axes),
    its MuJoCo sizes [G, 3] and the masks of its boxes and capsules [G] (the rest are
    spheres)."""
    spec = mujoco.MjSpec()
    add_hand(spec.worldbody, hand)
    m = spec.compile()
    d = mujoco.MjData(m)
    if not np.isin(m.geom_type, _PROBED_TYPES).all():
        raise ValueError("the hand has a geom type the table probe does not know")
    adr = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in DOF_NAMES])
    palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "palm")
    dof = load_default_reference().dof
    frames = sorted({*range(0, dof.shape[0], TABLE_PROBE_STRIDE), dof.shape[0] - 1})
    centres, axes = [], []
    for k in frames:
        d.qpos[adr] = dof[k]
        mujoco.mj_kinematics(m, d)
        to_hand = d.xmat[palm].reshape(3, 3)
        centres.append((d.geom_xpos - d.xpos[palm]) @ to_hand)
        axes.append(np.einsum("ji,gjk->gki", to_hand, d.geom_xmat.reshape(-1, 3, 3)))
    boxes = m.geom_type == mujoco.mjtGeom.mjGEOM_BOX
    capsules = m.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE
    out = (np.array(centres), np.ascontiguousarray(axes), m.geom_size.copy(), np.stack([boxes, capsules]))
    for a in out:
        a.setflags(write=False)  # cached, shared by threads
    return out


def lowest_hand_point(hand: HandSpec, quat: tuple[float, ...], palm: tuple[float, ...]) -> float:
    """m: the lowest point of any hand geom above the table top (negative: below it) with the
    palm origin at ``palm`` turned by ``quat`` (w, x, y, z), over the default reference's poses
    (``_probe``): each geom's support in world -Z, in closed form (sphere, capsule, box)."""
    centres, axes, size, (boxes, capsules) = _probe(hand)
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=np.float64))
    up = r.reshape(3, 3)[2]  # world z in the hand frame's components
    height = centres @ up  # [F, G]
    u = axes @ up  # [F, G, 3]: world z in each geom's frame
    below = np.where(
        boxes,
        np.sum(np.abs(u) * size, axis=-1),
        np.where(capsules, np.abs(u[..., 2]) * size[:, 1] + size[:, 0], size[:, 0]),
    )
    return float(palm[2] + np.min(height - below))


# The hand's geom types whose support lowest_hand_point knows in closed form.
_PROBED_TYPES = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (numpy's cross costs tens of microseconds on 3 values)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _floats(v: object) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(v, dtype=np.float64))
