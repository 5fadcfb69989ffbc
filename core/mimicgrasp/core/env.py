"""The grasp environment (METHOD sections 4-8): ``reset(rng, obj, hand)`` and
``step(state, action)``.

``step`` advances the state it is given (its ``MjData`` is updated in place for speed) and
is otherwise a pure function of (state, action): the same seed gives the same trajectory,
bit for bit. The only randomness is the initial finger pose noise drawn in ``reset``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING, cast

import mujoco
import numpy as np

from . import observation as obs_mod
from .approach import Approach, top
from .config import MAX_QVEL, SUBSTEPS
from .errors import InvalidInputError, SimulationDiverged, SimulationFailed
from .hand import MAX_DOF_SPEED, HandSpec, to_hand_frame
from .joints import DOF_EULER_SLOT, DOF_LOWER, DOF_UPPER, FINGERS, N_DOFS, N_JOINTS
from .metrics import phase_grid
from .objects import ObjectSpec
from .reference import Reference, load_default_reference
from .reward import JOINT_START, SETTINGS, TERM_NAMES, RewardInputs, RewardSetting, kernel_reals, reward_terms
from .scene import Scene, build_scene
from .wrist import wrist_offsets

if TYPE_CHECKING:
    from .net import PolicyNet

INIT_NOISE_RAD = 0.02  # uniform +/- noise on the initial finger pose (about 1 degree)
_SLOT_ROWS = np.array([s[0] for s in DOF_EULER_SLOT])
_SLOT_COLS = np.array([s[1] for s in DOF_EULER_SLOT])
_DISTMAX = 0.5  # m: mj_geomDistance search radius, beyond anything in the scene


@dataclass
class EnvState:
    """One episode in progress. ``data`` belongs to this episode alone."""

    scene: Scene
    reference: Reference
    setting: RewardSetting
    data: mujoco.MjData
    t: int = 0
    ref_tips: np.ndarray = field(default_factory=lambda: np.zeros((0, 5, 3)))
    prev_joint_pos: np.ndarray = field(default_factory=lambda: np.zeros((N_JOINTS, 3)))
    finger_length: np.ndarray = field(default_factory=lambda: np.zeros(len(FINGERS)))
    lift_rel: np.ndarray | None = None  # object minus palm position at lift start (reward r_h)
    wrist: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # wrist_offsets, per step
    sensed: Sensed | None = None  # what reset (or a numpy step) measured; None after a compiled step
    kernel: Kernel | None = None  # the compiled sense + observe, where it is built
    layout: obs_mod.Layout = obs_mod.PAPER  # what the observation holds (observation.LAYOUTS)
    general: GeneralFrame | None = None  # the general layout's per-episode constants

    @property
    def phase(self) -> float:
        return self.t / self.reference.n_steps

    @property
    def done(self) -> bool:
        return self.t >= self.reference.n_steps


@dataclass(slots=True)
class Sensed:
    """What one control step measures; the observation, reward and metrics read it.

    tips: float [5, 3] m hand frame. tip_vec: float [5, 3] m, fingertip surface to nearest
    object point, hand frame. tip_distance: float [5] m (negative when penetrating).
    touching: bool [5]. centroid_distance: m. penetration: m, deepest hand-object contact.
    Read-only by convention (not frozen: a frozen dataclass costs microseconds to build,
    and one is built every control step).
    """

    joint_pos: np.ndarray
    tips: np.ndarray
    tip_vec: np.ndarray
    tip_distance: np.ndarray
    touching: np.ndarray
    centroid_distance: float
    penetration: float


@dataclass(frozen=True)
class GeneralFrame:
    """What the general layout's extra fields need that stays fixed over an episode:
    extents: float [3] m, the object's full extents along its principal axes of inertia;
    approach: float [3], unit, world: the direction of the wrist's approach motion;
    palm_geom: the palm's collider (palm_to_surface is measured from it)."""

    extents: np.ndarray
    approach: np.ndarray
    palm_geom: int


class StepResult:
    """What one env.step returns; read-only by convention, as Sensed. obs: float64
    [state.layout.size]; terms: reward.TERM_NAMES -> float (empty without the reward).
    ``sensed`` is built when first read from the step's copy of the compiled step's output
    (most callers never read it: the recorder has what it needs)."""

    __slots__ = ("_raw", "_sensed", "done", "obs", "reward", "terms")
    obs: np.ndarray
    reward: float
    terms: dict[str, float]
    done: bool
    _sensed: Sensed | None
    _raw: np.ndarray | None

    def __init__(
        self,
        obs: np.ndarray,
        reward: float,
        terms: dict[str, float],
        sensed: Sensed | np.ndarray,
        done: bool,
    ) -> None:
        """``sensed``: a Sensed, or the compiled step's output buffer (a copy it may keep)."""
        self.obs, self.reward, self.terms, self.done = obs, reward, terms, done
        self._sensed, self._raw = (sensed, None) if isinstance(sensed, Sensed) else (None, sensed)

    @property
    def sensed(self) -> Sensed:
        if self._sensed is None:
            self._sensed = _sensed_of(cast(np.ndarray, self._raw))
        return self._sensed


def reference_tips(scene: Scene, ref: Reference) -> np.ndarray:
    """float [n + 1, 5, 3] m, hand frame: fingertips of the reference pose on this hand."""
    return _reference_tips(scene, ref.name, ref.dof.tobytes())


@functools.lru_cache(maxsize=256)
def _reference_tips(scene: Scene, name: str, dof_bytes: bytes) -> np.ndarray:
    del name  # part of the cache key only
    dof = np.ascontiguousarray(np.frombuffer(dof_bytes).reshape(-1, N_DOFS))
    d = mujoco.MjData(scene.model)
    world = np.empty((dof.shape[0], len(FINGERS), 3))
    qpos = np.ascontiguousarray(scene.dof_qpos, dtype=np.int64)
    tips = np.ascontiguousarray(scene.tip_geom, dtype=np.int64)
    if qpos.shape != (N_DOFS,) or tips.shape != (len(FINGERS),):
        raise RuntimeError(
            f"a scene has {N_DOFS} DoFs and {len(FINGERS)} fingertips, got {qpos.shape} and {tips.shape}"
        )
    # mj_kinematics frame by frame, in the compiled step (a Python loop took 2-3 ms a hand)
    _KERNEL.kinematics_tips(
        scene.model._address, d._address, qpos.ctypes.data, dof.ctypes.data, dof.shape[0],
        tips.ctypes.data, world.ctypes.data,
    )  # fmt: skip
    # The fingers' DoFs do not move the palm: one transform takes every frame to its frame.
    out = to_hand_frame(d, scene.palm_body, world.reshape(-1, 3)).reshape(world.shape)
    out.setflags(write=False)
    return out


def sense(scene: Scene, d: mujoco.MjData) -> Sensed:
    """Measure one control step. This runs every step of every episode (training and
    serving alike), so it keeps to a handful of whole-array operations."""
    m, og = scene.model, scene.object_geom
    fromto = np.empty((len(FINGERS), 6))
    dist = np.empty(len(FINGERS))
    for i, g in enumerate(scene.tip_geom_ids):
        dist[i] = mujoco.mj_geomDistance(m, d, g, og, _DISTMAX, fromto[i])
    if scene.object_ngeom > 1:  # a mesh's hulls: the nearest of them (_step.c alike)
        other = np.empty(6)
        for i, g in enumerate(scene.tip_geom_ids):
            for h in range(og + 1, og + scene.object_ngeom):
                dh = mujoco.mj_geomDistance(m, d, g, h, _DISTMAX, other)
                if dh < dist[i]:
                    dist[i], fromto[i] = dh, other
    palm = scene.palm_body
    xpos = d.xpos
    rot = d.xmat[palm].reshape(3, 3)
    tips_w = d.geom_xpos[scene.tip_geom]
    # Joint anchors and fingertips into the hand frame in one product.
    local = (np.concatenate((xpos[scene.joint_body], tips_w)) - xpos[palm]) @ rot
    ncon = d.ncon
    touching = np.zeros(len(FINGERS), dtype=bool)
    pen = 0.0
    if ncon:
        con = d.contact
        # One lookup per contact pair: which fingertip touches the object, and whether the
        # pair is the hand on the object (scene.pair_tip, scene.pair_hand_object).
        pair = con.geom[:ncon] @ scene.pair_stride
        tip = scene.pair_tip[pair]
        touching[tip[tip >= 0]] = True
        hand_obj = scene.pair_hand_object[pair]
        if hand_obj.any():
            pen = max(0.0, -float(con.dist[:ncon][hand_obj].min()))
    centroid = (scene.tip_mass @ tips_w) / scene.tip_mass_sum  # eq. 14
    dc = centroid - xpos[scene.object_body]
    return Sensed(
        joint_pos=local[:N_JOINTS],
        tips=local[N_JOINTS:],
        tip_vec=(fromto[:, 3:] - fromto[:, :3]) @ rot,
        tip_distance=dist,
        touching=touching,
        centroid_distance=math.sqrt(dc.dot(dc)),  # = np.linalg.norm, bit for bit
        penetration=pen,
    )


# -- the compiled sense + observe (_step.c) -------------------------------------------------

# The one path in production is the compiled step (docs/DESIGN.md "Environment": MuJoCo's
# native sensors measured 1.23x its cost). sense() and observe() above stay as its
# definition: tests set this to True to run them instead and compare (tests/test_kernel.py).
NUMPY_REFERENCE = False


def _load_kernel() -> ModuleType:
    """The C extension, built by setup.py against this MuJoCo; an ImportError otherwise."""
    try:
        from . import _step  # type: ignore[attr-defined]
    except ImportError as exc:
        raise ImportError(
            f"mimicgrasp.core._step is not built ({exc}): install the project with a C compiler "
            "(pip install -e . builds it against the pinned MuJoCo)"
        ) from exc
    lay = _step.layout()
    expected = {
        "n_tips": len(FINGERS),
        "n_joints": N_JOINTS,
        "n_dofs": N_DOFS,
        "mj_version": mujoco.mj_version(),  # built against this MuJoCo's headers
    }
    wrong = {k: (lay[k], v) for k, v in expected.items() if lay[k] != v}
    if wrong:
        raise ImportError(
            f"mimicgrasp.core._step was built for another core or MuJoCo (built, running: {wrong}):"
            " reinstall the project to rebuild it"
        )
    return cast(ModuleType, _step)


class Kernel:
    """One episode's plan for the compiled step (_step.c): the addresses of its MjModel,
    MjData and buffers, and the scene's indices, in the layout the extension reports. It
    keeps every array it points at alive for as long as the episode's state holds it."""

    __slots__ = (
        "_action", "_addr", "_advance", "_keep", "_n_steps", "_obs", "_out", "_plan", "_run",
        "_sense", "_terms",
    )  # fmt: skip

    def __init__(self, state: EnvState) -> None:
        lay = _LAYOUT
        sc, d = state.scene, state.data
        self._out = np.zeros(lay["out_size"])
        self._obs = np.zeros(state.layout.size)
        self._terms = np.zeros(lay["n_terms"])
        self._action = np.zeros(N_DOFS)
        prev = np.zeros(N_JOINTS * 3)
        pair_tip = np.ascontiguousarray(sc.pair_tip, dtype=np.int64)
        pair_hand = np.ascontiguousarray(sc.pair_hand_object, dtype=np.uint8)
        tip_mass = np.ascontiguousarray(sc.tip_mass, dtype=np.float64)
        wrist = np.ascontiguousarray(state.wrist, dtype=np.float64)
        dt = SUBSTEPS * sc.model.opt.timestep
        reals = np.array([sc.tip_mass_sum, sc.obj.size_factor, dt, MAX_DOF_SPEED, MAX_QVEL, _DISTMAX])
        if reals.size != lay["reals_size"]:
            raise RuntimeError(
                f"the compiled step expects {lay['reals_size']} reals, env.py has {reals.size}"
            )
        g = state.general
        general = np.zeros(lay["general_size"]) if g is None else np.concatenate([g.extents, g.approach])
        ref = state.reference
        ref_dof = np.ascontiguousarray(ref.dof, dtype=np.float64)
        ref_vel = np.ascontiguousarray(ref.velocity, dtype=np.float64)
        ref_tips = np.ascontiguousarray(state.ref_tips, dtype=np.float64)
        weights = kernel_reals(state.setting, sc.obj.size, state.finger_length)
        drift = np.zeros(4)
        if weights.size != lay["reward_size"] or general.size != lay["general_size"]:
            raise RuntimeError("the compiled step was built for other reward or general layouts")
        plan = np.zeros(lay["plan_size"], dtype=np.int64)
        scalars = {
            "model": sc.model._address,
            "data": d._address,
            "out": self._out.ctypes.data,
            "obs": self._obs.ctypes.data,
            "prev": prev.ctypes.data,
            "pair_tip": pair_tip.ctypes.data,
            "pair_hand": pair_hand.ctypes.data,
            "tip_mass": tip_mass.ctypes.data,
            "reals": reals.ctypes.data,
            "action": self._action.ctypes.data,
            "wrist": wrist.ctypes.data,
            "n_steps": state.reference.n_steps,
            "palm": sc.palm_body,
            "object_body": sc.object_body,
            "object_geom": sc.object_geom,
            "object_ngeom": sc.object_ngeom,
            "stride": sc.model.ngeom + 1,
            "finger_act_start": int(sc.finger_act[0]),
            "wrist_act_start": int(sc.wrist_act[0]),
            "substeps": SUBSTEPS,
            "obs_size": obs_mod.OBS_SIZE,
            **{f"off_{f}": _S[f].start for f in _KERNEL_OFFSETS},
            "general": 0 if g is None else general.ctypes.data,
            "palm_geom": 0 if g is None else g.palm_geom,
            **{f"off_{f}": _G[f].start for f in _KERNEL_GENERAL_OFFSETS},
            "reward": weights.ctypes.data,
            "ref_dof": ref_dof.ctypes.data,
            "ref_vel": ref_vel.ctypes.data,
            "ref_tips": ref_tips.ctypes.data,
            "terms": self._terms.ctypes.data,
            "drift": drift.ctypes.data,
            "lift_step": _lift_step(ref.timeline.lift_start, ref.n_steps),
        }
        for key, value in scalars.items():
            plan[lay[key]] = value
        for key, values in (
            ("tip_geom", sc.tip_geom),
            ("joint_body", sc.joint_body),
            ("dof_qpos", sc.dof_qpos),
            ("dof_qvel", sc.dof_qvel),
            ("angle_idx", _ANGLE_IDX),
            ("rate_idx", _RATE_IDX),
            ("joint_start", JOINT_START),
        ):
            plan[lay[key] : lay[key] + len(values)] = values
        self._keep: tuple[object, ...] = (
            plan, prev, pair_tip, pair_hand, tip_mass, wrist, reals, general, ref_dof, ref_vel,
            ref_tips, weights, drift, sc.model, d,
        )  # fmt: skip
        self._plan = plan
        self._addr = plan.ctypes.data
        self._n_steps = state.reference.n_steps
        self._sense, self._advance, self._run = _KERNEL.sense, _KERNEL.advance, _KERNEL.run

    @staticmethod
    def fits(scene: Scene) -> bool:
        """The compiled step writes the servos as two runs of actuators: fingers, wrist."""
        fingers, wrist = scene.finger_act, scene.wrist_act
        return bool(
            np.array_equal(fingers, np.arange(fingers[0], fingers[0] + N_DOFS))
            and np.array_equal(wrist, np.arange(wrist[0], wrist[0] + 3))
        )

    def sense(self, t: int, first: bool = False) -> tuple[Sensed, np.ndarray]:
        """Sense and observe control step ``t`` (``first``: joint velocities 0, as reset)."""
        self._sense(self._addr, t, first)
        return self.result()

    def advance(self, action: np.ndarray, t: int, reward: bool = False) -> int:
        """env.step's servo targets, physics and divergence check from step ``t``, then
        sense and observe (and with ``reward``, the reward: ``terms``): 0, or 1 (a
        non-finite action; nothing changed), 2 (diverged) or 3 (MuJoCo raised a fatal
        error: ``fatal_message``)."""
        self._action[:] = action
        code: int = self._advance(self._addr, t, reward)
        return code

    @property
    def address(self) -> int:
        """The plan's address (for _step's calls; valid while this kernel lives)."""
        return self._addr

    def run(self, net_address: int, t: int, n: int, reward: bool = False) -> tuple[int, int]:
        """The closed loop for up to ``n`` control steps from step ``t``: the policy network
        at ``net_address`` (net.PolicyNet, on this episode's observation layout) acts on each
        step's observation, then ``advance``'s work. (code, steps taken): code 0 after ``n``
        steps, else ``advance``'s code at the step that stopped, that step not taken."""
        code, taken = self._run(self._addr, net_address, t, n, reward)
        return int(code), int(taken)

    def action(self) -> np.ndarray:
        """A copy of the last action ``advance`` or ``run`` was given (rad/s, float [20])."""
        return self._action.copy()

    def terms(self) -> dict[str, float]:
        """The reward terms of the last ``advance`` with ``reward``, as reward.reward_terms."""
        return dict(zip(TERM_NAMES, self._terms.tolist(), strict=True))

    def record(self, rows: np.ndarray, obs: np.ndarray | None = None) -> None:
        """From now on, every ``sense`` and ``advance`` of control step t writes row t of
        ``rows`` (float64 [n + 1, RECORD_SIZE], laid out as RECORD) and, given ``obs``
        (float64 [n + 1, layout size]), its row t: the episode's record, kept as the step
        runs (rollout.EpisodeRecorder). The kernel keeps both arrays alive."""
        n1 = self._n_steps + 1
        want = [(rows, (n1, RECORD_SIZE)), *([] if obs is None else [(obs, (n1, self._obs.size))])]
        for a, shape in want:
            if a.shape != shape or a.dtype != np.float64 or not a.flags.c_contiguous or not a.flags.writeable:
                raise InvalidInputError(
                    f"a record must be writable C-ordered float64 {shape}, got {a.dtype} {a.shape}"
                )
        self._plan[_LAYOUT["record"]] = rows.ctypes.data
        self._plan[_LAYOUT["record_obs"]] = 0 if obs is None else obs.ctypes.data
        self._plan[_LAYOUT["record_obs_size"]] = self._obs.size
        self._keep = (*self._keep, rows, obs)

    def replay(self, actions: np.ndarray) -> None:
        """The physics alone of ``len(actions)`` control steps from step 0, stepped exactly as
        ``advance`` steps it (float [n, 20] rad/s, within bounds): the benchmark's floor."""
        a = np.ascontiguousarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != N_DOFS or a.shape[0] > self._n_steps:
            raise InvalidInputError(
                f"replay takes at most one episode of [n, {N_DOFS}] actions, got {a.shape}"
            )
        if _KERNEL.replay(self._addr, a.ctypes.data, a.shape[0]) == 3:
            raise _simulation_failed(-1, self.fatal_message())

    @staticmethod
    def fatal_message() -> str:
        """The MuJoCo fatal error that this thread's last compiled physics met."""
        message: str = _KERNEL.fatal_message()
        return message

    def result(self) -> tuple[Sensed, np.ndarray]:
        """What the last sense or advance measured, and the observation."""
        raw, obs = self.raw_result()
        return _sensed_of(raw), obs

    def raw_result(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the last sense or advance's output buffer (``_sensed_of`` reads it) and
        of the observation: they outlive the step; the buffers do not."""
        return self._out.copy(), self._obs.copy()


def _sensed_of(o: np.ndarray) -> Sensed:
    """The Sensed of a copy of the compiled step's output buffer."""
    return Sensed(
        joint_pos=o[_O_JOINT_POS].reshape(N_JOINTS, 3),
        tips=o[_O_TIPS].reshape(len(FINGERS), 3),
        tip_vec=o[_O_TIP_VEC].reshape(len(FINGERS), 3),
        tip_distance=o[_O_TIP_DIST],
        touching=o[_O_TOUCHING] > 0.5,
        centroid_distance=float(o[_O_CENTROID]),
        penetration=float(o[_O_PEN]),
    )


# The observation fields whose offsets the plan carries (as off_<field>).
_KERNEL_OFFSETS = (
    "phase",
    "scale",
    "tip_distance_sum",
    "centroid_distance",
    "joint_pos",
    "joint_vel",
    "tip_to_surface",
)
# The general layout's fields the compiled step writes (after the paper layout's).
_KERNEL_GENERAL_OFFSETS = ("object_extents", "object_axes", "up", "approach_axis", "palm_to_surface")
_KERNEL = _load_kernel()
_LAYOUT: dict[str, int] = _KERNEL.layout()  # read once
if tuple(sorted(TERM_NAMES, key=lambda k: _LAYOUT[f"term_{k}"])) != TERM_NAMES:
    raise ImportError("mimicgrasp.core._step orders the reward terms otherwise: reinstall the project")
_O_JOINT_POS = slice(_LAYOUT["out_joint_pos"], _LAYOUT["out_joint_pos"] + 3 * N_JOINTS)
_O_TIPS = slice(_LAYOUT["out_tips"], _LAYOUT["out_tips"] + 3 * len(FINGERS))
_O_TIP_VEC = slice(_LAYOUT["out_tip_vec"], _LAYOUT["out_tip_vec"] + 3 * len(FINGERS))
_O_TIP_DIST = slice(_LAYOUT["out_tip_distance"], _LAYOUT["out_tip_distance"] + len(FINGERS))
_O_TOUCHING = slice(_LAYOUT["out_touching"], _LAYOUT["out_touching"] + len(FINGERS))
_O_CENTROID, _O_PEN = _LAYOUT["out_centroid"], _LAYOUT["out_penetration"]


def _record_layout() -> dict[str, slice]:
    widths = {"dof": N_DOFS, "palm": 3, "object_pos": 3, "object_quat": 4, "touching": len(FINGERS)}
    widths |= {"centroid": 1, "penetration": 1, "terms": len(TERM_NAMES)}
    out = {k: slice(_LAYOUT[f"record_{k}"], _LAYOUT[f"record_{k}"] + n) for k, n in widths.items()}
    if sum(widths.values()) != _LAYOUT["record_size"] or out["terms"].stop != _LAYOUT["record_size"]:
        raise ImportError("mimicgrasp.core._step lays out the record otherwise: reinstall the project")
    return out


# One row of an episode's record per control step (rollout.EpisodeRecorder; the compiled
# step writes it as it runs, Kernel.record): the DoFs (rad), the palm's and the object's
# positions (m, world), the object's quaternion (w, x, y, z), the fingertips touching (0 or
# 1), the centroid distance and the penetration (m), and the step's reward terms
# (reward.TERM_NAMES' order; zero where the step had no reward).
RECORD: dict[str, slice] = _record_layout()
RECORD_SIZE: int = _LAYOUT["record_size"]


def kernel_available() -> bool:
    """Whether sense and observe run compiled (always, unless a test runs the reference)."""
    return not NUMPY_REFERENCE


_S = obs_mod.SLICES
# Flat observation indices of the DoFs' Euler slots (locked axes stay 0).
_ANGLE_IDX = _S["joint_angle"].start + _SLOT_ROWS * 3 + _SLOT_COLS
_RATE_IDX = _S["joint_ang_vel"].start + _SLOT_ROWS * 3 + _SLOT_COLS


def observe(state: EnvState, s: Sensed, joint_vel: np.ndarray) -> np.ndarray:
    """float64 [OBS_SIZE], laid out as observation.FIELDS."""
    d, sc = state.data, state.scene
    out = np.zeros(obs_mod.OBS_SIZE)
    out[_S["phase"].start] = state.phase
    out[_S["scale"].start] = sc.obj.size_factor
    out[_S["tip_distance_sum"].start] = np.maximum(s.tip_distance, 0.0).sum()
    out[_S["centroid_distance"].start] = s.centroid_distance
    out[_S["joint_pos"]] = s.joint_pos.ravel()
    out[_ANGLE_IDX] = d.qpos[sc.dof_qpos]
    out[_S["joint_vel"]] = joint_vel.ravel()
    out[_RATE_IDX] = d.qvel[sc.dof_qvel]
    out[_S["tip_to_surface"]] = s.tip_vec.ravel()
    return out


_G = obs_mod.GENERAL.slices


@functools.lru_cache(maxsize=512)  # one per scene (scenes hash by identity)
def principal_extents(scene: Scene) -> np.ndarray:
    """float [3] m, read-only: the object's full extents along its body's principal axes of
    inertia (the frame of ``MjData.ximat``), over the corners of its geoms' bounding boxes
    (exact for one primitive, whose frame those axes are) and the vertices of its meshes."""
    m, body = scene.model, scene.object_body
    points = []
    for g in np.flatnonzero(m.geom_bodyid == body):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = m.geom_dataid[g]
            adr, n = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
            local = np.asarray(m.mesh_vert[adr : adr + n], dtype=np.float64)
        else:
            centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
            local = centre + signs * half
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, m.geom_quat[g])
        points.append(local @ rot.reshape(3, 3).T + m.geom_pos[g])
    inertial = np.empty(9)
    mujoco.mju_quat2Mat(inertial, m.body_iquat[body])
    pts = (np.concatenate(points) - m.body_ipos[body]) @ inertial.reshape(3, 3)
    out = pts.max(axis=0) - pts.min(axis=0)
    out.setflags(write=False)
    return out


def _general_frame(state: EnvState) -> GeneralFrame:
    sc, ref = state.scene, state.reference
    k = round(ref.timeline.approach_end * ref.n_steps)
    # The wrist's slide targets are world displacements (wrist.WRIST_AXES).
    move = state.wrist[min(k, len(state.wrist) - 1)] - state.wrist[0]
    norm = float(np.linalg.norm(move))
    approach = move / norm if norm > 0 else np.array([0.0, 0.0, -1.0])
    palm_geom = int(mujoco.mj_name2id(sc.model, mujoco.mjtObj.mjOBJ_GEOM, "palm"))
    return GeneralFrame(principal_extents(sc), approach, palm_geom)


def observe_general(state: EnvState, g: GeneralFrame, paper_obs: np.ndarray) -> np.ndarray:
    """float64 [GENERAL.size]: the paper observation followed by the general fields
    (observation.GENERAL_FIELDS), all in the hand frame."""
    d, sc = state.data, state.scene
    rot = d.xmat[sc.palm_body].reshape(3, 3)
    out = np.empty(obs_mod.GENERAL.size)
    out[: obs_mod.OBS_SIZE] = paper_obs
    out[_G["object_extents"]] = g.extents
    # ximat's columns are the principal axes in the world; as rows, v @ rot is rot^T v.
    out[_G["object_axes"]] = (d.ximat[sc.object_body].reshape(3, 3).T @ rot).ravel()
    out[_G["up"]] = rot[2]
    out[_G["approach_axis"]] = g.approach @ rot
    fromto, other, nearest = np.empty(6), np.empty(6), math.inf
    for h in range(sc.object_geom, sc.object_geom + sc.object_ngeom):  # one geom, or a mesh's hulls
        dist = mujoco.mj_geomDistance(sc.model, d, g.palm_geom, h, _DISTMAX, other)
        if dist < nearest:
            nearest, fromto[:] = dist, other
    out[_G["palm_to_surface"]] = (fromto[3:] - fromto[:3]) @ rot
    return out


def _observed(state: EnvState, paper_obs: np.ndarray) -> np.ndarray:
    g = state.general
    return paper_obs if g is None else observe_general(state, g, paper_obs)


def reset(
    rng: np.random.Generator,
    obj: ObjectSpec,
    hand: HandSpec | None = None,
    reference: Reference | None = None,
    setting: str | RewardSetting = "ours",
    init_noise: float = INIT_NOISE_RAD,
    approach: Approach | None = None,
    layout: str | obs_mod.Layout = obs_mod.PAPER,
) -> tuple[EnvState, np.ndarray]:
    """Start an episode: the hand at its approach's start (``approach`` None: above the
    object, today's) in the reference's first pose. ``layout``: the observation's
    (observation.LAYOUTS), the policy's own."""
    if isinstance(layout, str):
        layout = obs_mod.layout_named(layout)
    hand = hand or HandSpec()
    ref = reference or load_default_reference()
    if isinstance(setting, str):
        if setting not in SETTINGS:
            raise InvalidInputError(f"reward setting must be one of {list(SETTINGS)}, got {setting!r}")
        setting = SETTINGS[setting]
    # The approach from above (approach.top) builds its scene (one cache entry, whatever a
    # planned copy's score says); a palm-down approach where top turns the hand, or that
    # places the object elsewhere in the hand (a nudge), is its own.
    today = approach is None or (
        approach.legacy and (t := top(obj, hand)).legacy and approach.grasp_pos == t.grasp_pos
    )
    scene = build_scene(hand, obj) if today else build_scene(hand, obj, approach)
    d = mujoco.MjData(scene.model)
    q0 = np.clip(ref.dof[0] + rng.uniform(-init_noise, init_noise, N_DOFS), DOF_LOWER, DOF_UPPER)
    d.qpos[scene.dof_qpos] = q0
    d.act[scene.model.actuator_actadr[scene.finger_act]] = q0
    mujoco.mj_forward(scene.model, d)
    lengths = np.array([hand.finger_length(f) for f in FINGERS])
    state = EnvState(scene, ref, setting, d, 0, reference_tips(scene, ref), finger_length=lengths)
    a = scene.approach
    state.wrist = (
        wrist_offsets(ref.timeline, ref.n_steps)
        if a.legacy
        else wrist_offsets(ref.timeline, ref.n_steps, a.direction, a.distance)
    )
    state.layout = layout
    if layout is not obs_mod.PAPER:
        state.general = _general_frame(state)
    if not NUMPY_REFERENCE:
        if not Kernel.fits(scene):
            raise RuntimeError("the scene's servos are not laid out as the compiled step writes them")
        state.kernel = Kernel(state)
        s, obs = state.kernel.sense(0, first=True)  # in the policy's layout
    else:
        s = sense(scene, d)
        obs = _observed(state, observe(state, s, np.zeros((N_JOINTS, 3))))
    state.prev_joint_pos = s.joint_pos
    state.sensed = s
    return state, obs


def step(state: EnvState, action: np.ndarray, *, reward: bool = True) -> StepResult:
    """Apply DoF velocities float [20] rad/s (clipped to +/- MAX_DOF_SPEED) for one control step.

    ``reward=False`` skips the reward (its terms come back empty and the reward as 0.0): a
    caller that only needs the motion and its metrics, the server, saves that time.
    """
    ref = state.reference
    if state.t >= ref.n_steps:
        raise InvalidInputError(f"the episode ended at step {ref.n_steps}; call reset")
    a = np.asarray(action, dtype=np.float64)
    sc, d = state.scene, state.data
    kernel = state.kernel if a.shape == (N_DOFS,) else None
    if kernel is not None:
        _raise_for(state, kernel.advance(a, state.t, reward))
        state.t += 1
        raw, obs = kernel.raw_result()  # in the policy's layout
        state.sensed = None  # the step's Sensed is built when read (StepResult.sensed)
        if not reward:
            return StepResult(obs, 0.0, {}, raw, state.done)
        terms = kernel.terms()
        return StepResult(obs, terms["total"], terms, raw, state.done)
    else:
        if a.shape != (N_DOFS,) or not np.isfinite(a).all():
            raise _bad_action(a)
        d.ctrl[sc.finger_act] = a.clip(-MAX_DOF_SPEED, MAX_DOF_SPEED)
        d.ctrl[sc.wrist_act] = state.wrist[state.t + 1]
        resets = _bad_state_warnings(d)
        try:
            mujoco.mj_step(sc.model, d, nstep=SUBSTEPS)
        except mujoco.FatalError as exc:
            raise _simulation_failed(state.t, str(exc)) from exc
        _check_divergence(d, state.t, resets)
        state.t += 1
        s = sense(sc, d)
        joint_vel = (s.joint_pos - state.prev_joint_pos) / (SUBSTEPS * sc.model.opt.timestep)
        obs = _observed(state, observe(state, s, joint_vel))
    state.prev_joint_pos = s.joint_pos
    state.sensed = s
    if not reward:
        return StepResult(obs, 0.0, {}, s, state.done)
    terms = _reward(state, s)
    return StepResult(obs, terms["total"], terms, s, state.done)


def step_batch(
    states: Sequence[EnvState], actions: np.ndarray, obs: np.ndarray, terms: np.ndarray
) -> np.ndarray:
    """``env.step`` with the reward for each of ``states`` (one episode each, all with the
    compiled step and one observation layout) with its row of ``actions`` (float [n, 20]
    rad/s), in one call without the GIL: the trainer's shards of environments. Writes row i
    of ``obs`` (float32 [n, layout size]) and of ``terms`` (float32 [n, len(TERM_NAMES)])
    where episode i stepped, and returns each episode's code (int64 [n]): 0 (stepped,
    ``state.t`` advanced, its record row written), 2 (diverged) or 3 (the physics failed):
    that episode is to be reset. A non-finite action raises InvalidInputError, as
    ``env.step`` does; the episodes before it in the batch have stepped."""
    n = len(states)
    a = np.ascontiguousarray(actions, dtype=np.float64)
    size = states[0].layout.size if n else 0
    if a.shape != (n, N_DOFS) or obs.shape != (n, size) or terms.shape != (n, len(TERM_NAMES)):
        raise InvalidInputError(
            f"step_batch takes [{n}, {N_DOFS}] actions into [{n}, {size}] observations and "
            f"[{n}, {len(TERM_NAMES)}] terms, got {a.shape}, {obs.shape} and {terms.shape}"
        )
    for out in (obs, terms):
        if out.dtype != np.float32 or not out.flags.c_contiguous or not out.flags.writeable:
            raise InvalidInputError(f"step_batch writes C-ordered float32 arrays, got {out.dtype}")
    plans = np.empty(n, dtype=np.int64)
    ts = np.empty(n, dtype=np.int64)
    for i, s in enumerate(states):
        if s.kernel is None or s.layout.size != size or s.t >= s.reference.n_steps:
            raise InvalidInputError(
                f"step_batch: episode {i} has no compiled step, another layout or has ended"
            )
        plans[i], ts[i] = s.kernel.address, s.t
    codes = np.zeros(n, dtype=np.int64)
    _KERNEL.advance_batch(
        plans.ctypes.data, n, a.ctypes.data, ts.ctypes.data, True, codes.ctypes.data,
        obs.ctypes.data, size, terms.ctypes.data,
    )  # fmt: skip
    for i, s in enumerate(states):
        if codes[i] == 0:
            s.t += 1
            s.sensed = None
    bad = np.flatnonzero(codes == 1)
    if bad.size:
        raise _bad_action(a[bad[0]])
    return codes


def run(state: EnvState, net: PolicyNet, n: int, *, reward: bool = True) -> int:
    """``n`` control steps (at most to the episode's end) of the closed loop in the compiled
    step, ``net`` acting on each observation: the steps ``env.step`` takes with the actions
    ``net.act`` gives, bit for bit, without returning to Python between them. The steps
    taken; ``env.step``'s errors for the step that stopped, the steps before it kept (their
    record rows written). Needs the compiled step and a net on the episode's layout."""
    if state.kernel is None:
        raise InvalidInputError("env.run needs the compiled step (env.Kernel): this episode runs in numpy")
    if net.in_size != state.layout.size or net.out_size != N_DOFS:
        raise InvalidInputError(
            f"the policy network maps {net.in_size} -> {net.out_size} values; this episode "
            f"observes {state.layout.size} and acts on {N_DOFS}"
        )
    ref = state.reference
    n = min(n, ref.n_steps - state.t)
    if n <= 0:
        raise InvalidInputError(f"the episode ended at step {ref.n_steps}; call reset")
    code, taken = state.kernel.run(net.address, state.t, n, reward)
    state.t += taken
    state.sensed = None
    _raise_for(state, code)
    return taken


def _bad_action(a: np.ndarray) -> InvalidInputError:
    return InvalidInputError(f"action must be {N_DOFS} finite velocities (rad/s), got {a!r}")


def _raise_for(state: EnvState, code: int) -> None:
    """env.step's error for a compiled step's code from step ``state.t`` (0: none): 1 a
    non-finite action (nothing changed), 2 diverged, 3 MuJoCo's fatal error."""
    kernel = cast(Kernel, state.kernel)
    if code == 1:
        raise _bad_action(kernel.action())
    if code == 2:
        _check_divergence(state.data, state.t, -1)  # raises, with the message of the numpy path
    if code == 3:
        raise _simulation_failed(state.t, kernel.fatal_message())


def _reward(state: EnvState, s: Sensed) -> dict[str, float]:
    """reward.reward_terms of the step just taken, its inputs gathered in numpy: the
    definition the compiled step's reward is checked against."""
    sc, d, ref = state.scene, state.data, state.reference
    k = state.t
    # r_h: the object's drift in the palm frame since lift start, read as metrics.py reads
    # slip (the palm only translates, so world differences are palm-frame differences).
    drift = 0.0
    k_lift = _lift_step(ref.timeline.lift_start, ref.n_steps)
    if k >= k_lift:
        rel = d.xpos[sc.object_body] - d.xpos[sc.palm_body]
        if k == k_lift or state.lift_rel is None:
            state.lift_rel = rel
        drift = float(np.linalg.norm(rel - state.lift_rel))
    return reward_terms(
        RewardInputs(
            phase=state.phase,
            dof=d.qpos[sc.dof_qpos],
            ref_dof=ref.dof[k],
            dof_vel=d.qvel[sc.dof_qvel],
            ref_dof_vel=ref.velocity[k],
            tips=s.tips,
            ref_tips=state.ref_tips[k],
            tip_distance=s.tip_distance,
            touching=s.touching,
            centroid_distance=s.centroid_distance,
            finger_length=state.finger_length,
            object_size=sc.obj.size,
            object_drift=drift,
            penetration=s.penetration,
        ),
        state.setting,
    )


@functools.lru_cache(maxsize=16)
def _lift_step(lift_start: float, n_steps: int) -> int:
    """The first control step at or past lift start, as metrics.grasp_metrics finds it."""
    return int(np.searchsorted(phase_grid(n_steps), lift_start))


_BAD_STATE = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


_BAD_STATE_IDX = tuple(int(w) for w in _BAD_STATE)


def _bad_state_warnings(d: mujoco.MjData) -> int:
    n = d.warning.number
    return sum(int(n[i]) for i in _BAD_STATE_IDX)


def _simulation_failed(t: int, message: str) -> SimulationFailed:
    where = f"at control step {t + 1}" if t >= 0 else "in the replay"
    return SimulationFailed(f"MuJoCo stopped the simulation {where}: {message.splitlines()[0]}")


def _check_divergence(d: mujoco.MjData, t: int, resets_before: int) -> None:
    # MuJoCo resets the state itself when it meets NaN or huge values (a "bad QPOS/QVEL/QACC"
    # warning):
    # that reset is a divergence too, though the state it leaves is finite.
    reset = _bad_state_warnings(d) > resets_before
    # NaN fails every comparison, so one bound check also catches non-finite speeds.
    qvel = d.qvel
    fast = not (float(qvel.max()) <= MAX_QVEL and float(qvel.min()) >= -MAX_QVEL)
    if reset or fast or not np.isfinite(d.qpos).all():
        raise SimulationDiverged(
            f"simulation diverged at control step {t + 1}: expected finite joint speeds below "
            f"{MAX_QVEL} rad/s, got max |qvel| = {np.max(np.abs(d.qvel)):.3g}"
        )
