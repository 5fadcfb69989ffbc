"""The grasp environment (METHOD sections 4-8): ``reset(rng, obj, hand)`` and
``step(state, action)``.

``step`` advances the state it is given (its ``MjData`` is updated in place for speed) and
is otherwise a pure function of (state, action): the same seed gives the same trajectory,
bit for bit. The only randomness is the initial finger pose noise drawn in ``reset``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from . import observation as obs_mod
from .config import MAX_QVEL, SUBSTEPS
from .errors import InvalidInputError, SimulationDiverged
from .hand import MAX_DOF_SPEED, HandSpec
from .joints import DOF_EULER_SLOT, DOF_LOWER, DOF_UPPER, FINGERS, N_DOFS, N_JOINTS
from .objects import ObjectSpec
from .reference import Reference, load_default_reference
from .reward import SETTINGS, RewardInputs, RewardSetting, reward_terms
from .scene import Scene, build_scene
from .wrist import wrist_offsets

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


@dataclass(slots=True)
class StepResult:  # read-only by convention, as Sensed
    obs: np.ndarray  # float64 [OBS_SIZE]
    reward: float
    terms: dict[str, float]
    sensed: Sensed
    done: bool


def _to_hand(d: mujoco.MjData, palm: int, points: np.ndarray) -> np.ndarray:
    """World points float [k, 3] -> hand frame."""
    rot = d.xmat[palm].reshape(3, 3)
    return (points - d.xpos[palm]) @ rot


def reference_tips(scene: Scene, ref: Reference) -> np.ndarray:
    """float [n + 1, 5, 3] m, hand frame: fingertips of the reference pose on this hand."""
    return _reference_tips(scene, ref.name, ref.dof.tobytes())


@functools.lru_cache(maxsize=256)
def _reference_tips(scene: Scene, name: str, dof_bytes: bytes) -> np.ndarray:
    del name  # part of the cache key only
    dof = np.frombuffer(dof_bytes).reshape(-1, N_DOFS)
    d = mujoco.MjData(scene.model)
    out = np.empty((dof.shape[0], len(FINGERS), 3))
    for k, q in enumerate(dof):
        d.qpos[scene.dof_qpos] = q
        mujoco.mj_kinematics(scene.model, d)
        out[k] = _to_hand(d, scene.palm_body, d.geom_xpos[scene.tip_geom])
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


_S = obs_mod.SLICES
# Flat observation indices of the DoFs' Euler slots (locked axes stay 0).
_ANGLE_IDX = _S["joint_angle"].start + _SLOT_ROWS * 3 + _SLOT_COLS
_RATE_IDX = _S["joint_ang_vel"].start + _SLOT_ROWS * 3 + _SLOT_COLS


def observe(state: EnvState, s: Sensed, joint_vel: np.ndarray) -> np.ndarray:
    """float64 [OBS_SIZE], laid out as observation.FIELDS."""
    d, sc = state.data, state.scene
    out = np.zeros(obs_mod.OBS_SIZE)
    out[_S["phase"].start] = state.phase
    out[_S["scale"].start] = sc.obj.scale
    out[_S["tip_distance_sum"].start] = np.maximum(s.tip_distance, 0.0).sum()
    out[_S["centroid_distance"].start] = s.centroid_distance
    out[_S["joint_pos"]] = s.joint_pos.ravel()
    out[_ANGLE_IDX] = d.qpos[sc.dof_qpos]
    out[_S["joint_vel"]] = joint_vel.ravel()
    out[_RATE_IDX] = d.qvel[sc.dof_qvel]
    out[_S["tip_to_surface"]] = s.tip_vec.ravel()
    return out


def reset(
    rng: np.random.Generator,
    obj: ObjectSpec,
    hand: HandSpec | None = None,
    reference: Reference | None = None,
    setting: str | RewardSetting = "ours",
    init_noise: float = INIT_NOISE_RAD,
) -> tuple[EnvState, np.ndarray]:
    """Start an episode: the hand above the object in the reference's first pose."""
    hand = hand or HandSpec()
    ref = reference or load_default_reference()
    if isinstance(setting, str):
        if setting not in SETTINGS:
            raise InvalidInputError(f"reward setting must be one of {list(SETTINGS)}, got {setting!r}")
        setting = SETTINGS[setting]
    scene = build_scene(hand, obj)
    d = mujoco.MjData(scene.model)
    q0 = np.clip(ref.dof[0] + rng.uniform(-init_noise, init_noise, N_DOFS), DOF_LOWER, DOF_UPPER)
    d.qpos[scene.dof_qpos] = q0
    d.act[scene.model.actuator_actadr[scene.finger_act]] = q0
    mujoco.mj_forward(scene.model, d)
    lengths = np.array([hand.finger_length(f) for f in FINGERS])
    state = EnvState(scene, ref, setting, d, 0, reference_tips(scene, ref), finger_length=lengths)
    state.wrist = wrist_offsets(ref.timeline, ref.n_steps)
    s = sense(scene, d)
    state.prev_joint_pos = s.joint_pos
    return state, observe(state, s, np.zeros((N_JOINTS, 3)))


def step(state: EnvState, action: np.ndarray, *, reward: bool = True) -> StepResult:
    """Apply DoF velocities float [20] rad/s (clipped to +/- MAX_DOF_SPEED) for one control step.

    ``reward=False`` skips the reward (its terms come back empty and the reward as 0.0): a
    caller that only needs the motion and its metrics, the server, saves that time.
    """
    ref = state.reference
    if state.t >= ref.n_steps:
        raise InvalidInputError(f"the episode ended at step {ref.n_steps}; call reset")
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (N_DOFS,) or not np.isfinite(a).all():
        raise InvalidInputError(f"action must be {N_DOFS} finite velocities (rad/s), got {a!r}")
    sc, d = state.scene, state.data
    d.ctrl[sc.finger_act] = a.clip(-MAX_DOF_SPEED, MAX_DOF_SPEED)
    d.ctrl[sc.wrist_act] = state.wrist[state.t + 1]
    resets = _bad_state_warnings(d)
    mujoco.mj_step(sc.model, d, nstep=SUBSTEPS)
    _check_divergence(d, state.t, resets)
    state.t += 1
    s = sense(sc, d)
    joint_vel = (s.joint_pos - state.prev_joint_pos) / (SUBSTEPS * sc.model.opt.timestep)
    state.prev_joint_pos = s.joint_pos
    obs = observe(state, s, joint_vel)
    if not reward:
        return StepResult(obs, 0.0, {}, s, state.done)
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
    terms = reward_terms(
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
        ),
        state.setting,
    )
    return StepResult(obs, terms["total"], terms, s, state.done)


@functools.lru_cache(maxsize=16)
def _lift_step(lift_start: float, n_steps: int) -> int:
    """The first control step at or past lift start, as metrics.grasp_metrics finds it."""
    return int(np.searchsorted(np.arange(n_steps + 1) / n_steps, lift_start))


_BAD_STATE = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


_BAD_STATE_IDX = tuple(int(w) for w in _BAD_STATE)


def _bad_state_warnings(d: mujoco.MjData) -> int:
    n = d.warning.number
    return sum(int(n[i]) for i in _BAD_STATE_IDX)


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
