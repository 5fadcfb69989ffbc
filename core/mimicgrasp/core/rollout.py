"""The one closed-loop rollout: every caller (trainer evaluation, server, tests, baselines)
runs a policy through the environment here and gets the trajectory and all metrics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from . import env
from .config import CONTROL_DT_S
from .hand import HandSpec
from .metrics import GraspMetrics, TrajectoryView, grasp_metrics
from .objects import ObjectSpec
from .reference import Reference, load_default_reference
from .wrist import LIFT_HEIGHT_M


class Policy(Protocol):
    """Maps an observation (float [OBS_SIZE], observation.FIELDS) to DoF velocities
    (float [20], rad/s, joint-table order). ``reset`` is called before each episode."""

    def reset(self) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Trajectory:
    """One row per control step 0..n (row 0 is the initial state).

    time: float [n+1] s. dof: float [n+1, 20] rad. palm_pos: float [n+1, 3] m world (the
    palm's orientation is fixed: wrist.PALM_DOWN_QUAT). object_pos: float [n+1, 3] m world.
    object_quat: float [n+1, 4] (w, x, y, z). touching: bool [n+1, 5]. centroid_distance,
    penetration: float [n+1] m. terms: reward term -> float [n] (steps 1..n).
    obs: float [n+1, OBS_SIZE] when recorded, else None.
    """

    time: np.ndarray
    dof: np.ndarray
    palm_pos: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    touching: np.ndarray
    centroid_distance: np.ndarray
    penetration: np.ndarray
    terms: dict[str, np.ndarray]
    obs: np.ndarray | None


@dataclass(frozen=True)
class RolloutResult:
    obj: ObjectSpec
    hand: HandSpec
    reference: Reference
    seed: int
    trajectory: Trajectory
    metrics: GraspMetrics

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.trajectory.terms["total"]))


class EpisodeRecorder:
    """Collects one episode step by step and turns it into a Trajectory and its metrics.
    The rollout below and the trainer's batched workers both record through it."""

    def __init__(self, record_obs: bool = False) -> None:
        self.rows: dict[str, list[np.ndarray]] = {
            k: [] for k in ("dof", "palm", "opos", "oquat", "touch", "dc", "pen")
        }
        self.terms: dict[str, list[float]] = {}
        self.obs: list[np.ndarray] | None = [] if record_obs else None

    def add(self, state: env.EnvState, sensed: env.Sensed, obs: np.ndarray) -> None:
        d, sc = state.data, state.scene
        r = self.rows
        r["dof"].append(d.qpos[sc.dof_qpos].copy())
        r["palm"].append(d.xpos[sc.palm_body].copy())
        r["opos"].append(d.xpos[sc.object_body].copy())
        r["oquat"].append(d.xquat[sc.object_body].copy())
        r["touch"].append(sensed.touching)
        r["dc"].append(np.array(sensed.centroid_distance))
        r["pen"].append(np.array(sensed.penetration))
        if self.obs is not None:
            self.obs.append(obs)

    def add_step(self, state: env.EnvState, res: env.StepResult) -> None:
        self.add(state, res.sensed, res.obs)
        for k, v in res.terms.items():
            self.terms.setdefault(k, []).append(v)

    def trajectory(self) -> Trajectory:
        r = {k: np.array(v) for k, v in self.rows.items()}
        n1 = r["dof"].shape[0]
        return Trajectory(
            time=np.arange(n1) * CONTROL_DT_S,
            dof=r["dof"],
            palm_pos=r["palm"],
            object_pos=r["opos"],
            object_quat=r["oquat"],
            touching=r["touch"].astype(bool),
            centroid_distance=r["dc"],
            penetration=r["pen"],
            terms={k: np.array(v) for k, v in self.terms.items()},
            obs=None if self.obs is None else np.array(self.obs),
        )


def rollout(
    policy: Policy,
    obj: ObjectSpec,
    hand: HandSpec | None = None,
    *,
    reference: Reference | None = None,
    seed: int = 0,
    setting: str = "ours",
    record_obs: bool = False,
    init_noise: float = env.INIT_NOISE_RAD,
) -> RolloutResult:
    """Run ``policy`` closed-loop for one episode; raise SimulationDiverged if physics breaks."""
    hand = hand or HandSpec()
    ref = reference or load_default_reference()
    state, obs = env.reset(np.random.default_rng(seed), obj, hand, ref, setting, init_noise)
    rec = EpisodeRecorder(record_obs)
    rec.add(state, env.sense(state.scene, state.data), obs)
    policy.reset()
    while not state.done:
        res = env.step(state, policy.act(obs))
        obs = res.obs
        rec.add_step(state, res)
    traj = rec.trajectory()
    return RolloutResult(obj, hand, ref, seed, traj, episode_metrics(traj, obj, ref))


def episode_metrics(traj: Trajectory, obj: ObjectSpec, ref: Reference) -> GraspMetrics:
    """All metrics of one recorded episode (metrics.py)."""
    tl = ref.timeline
    view = TrajectoryView(
        dof=traj.dof,
        ref_dof=ref.dof,
        palm_pos=traj.palm_pos,
        object_pos=traj.object_pos,
        touching=traj.touching,
        centroid_distance=traj.centroid_distance,
        penetration=traj.penetration,
        phase=np.arange(ref.n_steps + 1) / ref.n_steps,
        control_dt=CONTROL_DT_S,
    )
    return grasp_metrics(view, obj.size, LIFT_HEIGHT_M, tl.close_end, tl.lift_start, tl.lift_end)
