"""The one closed-loop rollout: every caller (trainer evaluation, server, tests, baselines)
runs a policy through the environment here and gets the trajectory and all metrics."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from . import env
from .approach import Approach
from .config import CONTROL_DT_S
from .errors import InvalidInputError, PolicyOutputError, RolloutTimeout, SimulationDiverged, SimulationFailed
from .hand import HandSpec
from .joints import N_DOFS
from .metrics import GraspMetrics, TrajectoryView, grasp_metrics, phase_grid
from .objects import ObjectSpec
from .observation import PAPER, Layout
from .reference import Reference, load_default_reference
from .reward import TERM_NAMES
from .wrist import LIFT_HEIGHT_M

if TYPE_CHECKING:
    from .net import PolicyNet

# The rollout's deadline is checked every CHECK_EVERY control steps (the compiled closed
# loop runs that many at a time).
CHECK_EVERY = 10


class Policy(Protocol):
    """Maps an observation (float [layout.size], of its ``layout``; a policy without one
    takes the paper layout, observation.PAPER) to DoF velocities (float [20], rad/s,
    joint-table order). ``reset`` is called before each episode."""

    def reset(self) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Trajectory:
    """One row per control step 0..n (row 0 is the initial state).

    time: float [n+1] s. dof: float [n+1, 20] rad. palm_pos: float [n+1, 3] m world (the
    palm's orientation is fixed: its approach's ``quat``, wrist.PALM_DOWN_QUAT from above).
    object_pos: float [n+1, 3] m world.
    object_quat: float [n+1, 4] (w, x, y, z). touching: bool [n+1, 5]. centroid_distance,
    penetration: float [n+1] m. terms: reward term -> float [n] (steps 1..n).
    obs: float [n+1, layout size] when recorded, else None.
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
    approach: Approach | None = None  # the wrist's; None: today's from above

    @property
    def episode_return(self) -> float:
        if "total" not in self.trajectory.terms:
            raise InvalidInputError("this rollout ran with reward=False: it has no return")
        return float(np.sum(self.trajectory.terms["total"]))


class EpisodeRecorder:
    """Collects one episode step by step, into one row a control step (env.RECORD, sized
    for the episode up front), and turns it into a Trajectory and its metrics. The rollout
    below and the trainer's batched workers both record through it. After ``begin``, the
    compiled step writes the rows as it runs; otherwise ``add`` writes them from numpy."""

    def __init__(self, n_steps: int, record_obs: bool = False, layout: Layout = PAPER) -> None:
        n1 = n_steps + 1
        self.k = 0
        self.rows = np.zeros((n1, env.RECORD_SIZE))
        self.obs: np.ndarray | None = np.zeros((n1, layout.size)) if record_obs else None
        self.with_terms = False
        self._bound = False

    def begin(self, state: env.EnvState, obs: np.ndarray) -> None:
        """Row 0 from what ``env.reset`` measured; from the next step on, the compiled step
        writes the rows (env.Kernel.record), or ``add_step`` does where it runs in numpy."""
        self.add(state, state.sensed or env.sense(state.scene, state.data), obs)
        if state.kernel is not None:
            state.kernel.record(self.rows, self.obs)
            self._bound = True

    def add(self, state: env.EnvState, sensed: env.Sensed, obs: np.ndarray) -> None:
        d, sc, k = state.data, state.scene, self.k
        if k >= self.rows.shape[0]:
            raise InvalidInputError(f"the recorder holds {self.rows.shape[0]} rows; the episode is longer")
        row, f = self.rows[k], env.RECORD
        row[f["dof"]] = d.qpos[sc.dof_qpos]
        row[f["palm"]] = d.xpos[sc.palm_body]
        row[f["object_pos"]] = d.xpos[sc.object_body]
        row[f["object_quat"]] = d.xquat[sc.object_body]
        row[f["touching"]] = sensed.touching
        row[f["centroid"]] = sensed.centroid_distance
        row[f["penetration"]] = sensed.penetration
        if self.obs is not None:
            self.obs[k] = obs
        self.k = k + 1

    def add_step(self, state: env.EnvState, res: env.StepResult) -> None:
        """The step that ``env.step`` just took (to step ``state.t``)."""
        if self._bound:  # the compiled step wrote row state.t
            if state.t != self.k:
                raise InvalidInputError(f"the recorder is at row {self.k}, the episode at step {state.t}")
            self.k = state.t + 1
        else:
            self.add(state, res.sensed, res.obs)
            if res.terms:
                self.rows[self.k - 1, env.RECORD["terms"]] = [res.terms[n] for n in TERM_NAMES]
        self.with_terms = self.with_terms or bool(res.terms)

    @property
    def bound(self) -> bool:
        """Whether the compiled step writes the rows (``begin`` with a kernel)."""
        return self._bound

    def caught_up(self, state: env.EnvState, reward: bool) -> None:
        """After ``env.run`` took steps to ``state.t``: the compiled step wrote their rows."""
        if not self._bound:
            raise InvalidInputError("env.run records through the compiled step: call begin with a kernel")
        self.k = state.t + 1
        self.with_terms = self.with_terms or reward

    def last_terms(self) -> np.ndarray:
        """float [len(TERM_NAMES)], a view: the reward terms of the last step recorded."""
        return self.rows[self.k - 1, env.RECORD["terms"]]

    def trajectory(self) -> Trajectory:
        n1, rows, f = self.k, self.rows[: self.k], env.RECORD

        def column(name: str) -> np.ndarray:
            return np.ascontiguousarray(rows[:, f[name]])

        terms = rows[1:, f["terms"]]  # steps 1..n
        return Trajectory(
            time=np.arange(n1) * CONTROL_DT_S,
            dof=column("dof"),
            palm_pos=column("palm"),
            object_pos=column("object_pos"),
            object_quat=column("object_quat"),
            touching=rows[:, f["touching"]] > 0.5,
            centroid_distance=column("centroid")[:, 0],
            penetration=column("penetration")[:, 0],
            terms={n: terms[:, i].copy() for i, n in enumerate(TERM_NAMES)} if self.with_terms else {},
            obs=None if self.obs is None else self.obs[:n1],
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
    reward: bool = True,
    deadline: float | None = None,
    approach: Approach | None = None,
) -> RolloutResult:
    """Run ``policy`` closed-loop for one episode; raise SimulationDiverged if physics breaks.
    ``approach`` (approach.plan): the wrist's; None is today's from above, bit for bit.

    ``reward=False`` leaves the reward out (``trajectory.terms`` is empty): the motion and
    every metric are the same, bit for bit. ``deadline`` (``time.monotonic()`` seconds): past
    it, raise RolloutTimeout (checked every 10 control steps), so that a caller's time limit
    stops the work, not only the wait for it."""
    hand = hand or HandSpec()
    ref = reference or load_default_reference()
    layout: Layout = getattr(policy, "layout", PAPER)
    rng = np.random.default_rng(seed)
    state, obs = env.reset(rng, obj, hand, ref, setting, init_noise, approach, layout)
    rec = EpisodeRecorder(ref.n_steps, record_obs, layout)
    rec.begin(state, obs)
    policy.reset()
    # The exporter's network runs inside the compiled closed loop where the episode has one.
    net: PolicyNet | None = getattr(policy, "net", None) if rec.bound else None
    while not state.done:
        if deadline is not None and state.t % CHECK_EVERY == 0 and time.monotonic() > deadline:
            raise RolloutTimeout(
                f"the rollout passed its time limit at control step {state.t} of {ref.n_steps}"
            )
        action = None
        try:
            if net is not None:  # the closed loop in C: the steps of the loop below
                env.run(state, net, CHECK_EVERY - state.t % CHECK_EVERY, reward=reward)
                rec.caught_up(state, reward)
                continue
            action = policy.act(obs)
            res = env.step(state, action, reward=reward)  # it checks the action's shape and values
        except InvalidInputError as exc:  # the step is not taken; the steps before it are recorded
            if action is None and state.kernel is not None:
                action = state.kernel.action()  # what the network gave
            raise PolicyOutputError(
                f"the policy produced non-finite or misshapen actions at control step {state.t + 1}: "
                f"expected {N_DOFS} finite velocities, got {np.asarray(action)!r}"
            ) from exc
        obs = res.obs
        rec.add_step(state, res)
    traj = rec.trajectory()
    return RolloutResult(
        obj, hand, ref, seed, traj, episode_metrics(traj, obj, ref), approach or state.scene.approach
    )


@dataclass(frozen=True)
class RolloutJob:
    """One episode of ``rollout_many``: rollout's arguments but the policy."""

    obj: ObjectSpec
    hand: HandSpec | None = None
    seed: int = 0
    reference: Reference | None = None
    setting: str = "ours"
    record_obs: bool = False
    reward: bool = True
    approach: Approach | None = None


def rollout_many(
    policy: Callable[[], Policy],
    jobs: Sequence[RolloutJob],
    threads: int,
    *,
    deadline: float | None = None,
) -> list[RolloutResult]:
    """``rollout`` of every job, in ``threads`` threads of this process; results in job order,
    each the same, bit for bit, as a rollout run alone (every episode has its own MjData; the
    compiled scenes are read only). The physics and the policy's inference release the GIL
    (env.Kernel.advance, onnxruntime), so threads use the cores a batch of grasps needs
    without a process each. ``policy`` makes each thread's policy, called once per thread:
    ``lambda: onnx_policy`` shares one OnnxPolicy (its ``act`` is safe in several threads); a
    policy that keeps state across an episode's steps (the baselines) needs one per thread.
    The first failure (divergence, a bad policy output, ``deadline`` passed) is raised."""
    if threads < 1:
        raise InvalidInputError(f"threads must be at least 1, got {threads}")
    local = threading.local()

    def run(job: RolloutJob) -> RolloutResult:
        pol = getattr(local, "policy", None)
        if pol is None:
            pol = local.policy = policy()
        return rollout(
            pol,
            job.obj,
            job.hand,
            reference=job.reference,
            seed=job.seed,
            setting=job.setting,
            record_obs=job.record_obs,
            reward=job.reward,
            deadline=deadline,
            approach=job.approach,
        )

    if threads == 1 or len(jobs) <= 1:
        return [run(j) for j in jobs]
    with ThreadPoolExecutor(min(threads, len(jobs)), thread_name_prefix="rollout") as pool:
        return list(pool.map(run, jobs))


# A grasp is clean where it holds and no part of the hand went deeper than this into the
# object (mm; the penetration target on sized objects): the physics check runs on
# while no candidate is clean, and clean candidates rank first (docs/DESIGN.md "Approaches").
CLEAN_PENETRATION_MM = 2.0


def held_clean(m: GraspMetrics, limit_mm: float = CLEAN_PENETRATION_MM) -> bool:
    """Held, and never more than ``limit_mm`` into the object."""
    return m.hold_success and m.max_penetration_mm <= limit_mm


def candidate_rank(
    res: RolloutResult, limit_mm: float = CLEAN_PENETRATION_MM
) -> tuple[bool, bool, float, float]:
    """The order of candidates (docs/DESIGN.md "Approaches"): held first, the clean among
    them first (``held_clean``), then higher Sim, then less penetration; ``sorted`` keeps the
    planner's order among equals."""
    m = res.metrics
    return (not m.hold_success, not held_clean(m, limit_mm), -m.sim, m.max_penetration_mm)


# The errors of a rollout whose physics broke (env's divergence check, MuJoCo's fatal error):
# the physics check passes over such a candidate (until_held).
BROKEN: tuple[type[Exception], ...] = (SimulationDiverged, SimulationFailed)


def until_held(
    run: Callable[[Approach], RolloutResult],
    approaches: Sequence[Approach],
    done: Sequence[RolloutResult | BaseException] = (),
    limit_mm: float = CLEAN_PENETRATION_MM,
) -> list[RolloutResult]:
    """``done`` and then ``run`` of each of ``approaches`` in turn while none of the results so
    far holds clean (``held_clean`` within ``limit_mm``; the physics check of the planner's
    order, docs/DESIGN.md "Approaches"): every result in order, the last the first that held
    clean if any did. ``best_candidate`` of the list is the answer.

    An approach whose physics breaks (``BROKEN``: SimulationDiverged, SimulationFailed) is
    passed over (it is not in the list; the next one runs), so that one unstable candidate
    does not lose the answer of the others; when no approach simulated at all, the first such
    error is raised. ``done`` may hold the outcomes of candidates run at once, each a result or
    its error (``asyncio.gather(..., return_exceptions=True)``): a broken one is passed over
    the same way, any other error is raised before anything runs."""
    out: list[RolloutResult] = []
    broken: BaseException | None = None
    for r in done:
        if isinstance(r, BROKEN):
            broken = broken or r
        elif isinstance(r, BaseException):
            raise r
        else:
            out.append(r)
    for a in approaches:
        if any(held_clean(r.metrics, limit_mm) for r in out):
            break
        try:
            out.append(run(a))
        except BROKEN as exc:
            broken = broken or exc
    if not out and broken is not None:
        raise broken
    return out


def best_candidate(results: Sequence[RolloutResult], limit_mm: float = CLEAN_PENETRATION_MM) -> int:
    """The index of the best of ``results`` by ``candidate_rank`` (the first among equals)."""
    if not results:
        raise InvalidInputError("no candidates to choose from")
    return min(range(len(results)), key=lambda k: candidate_rank(results[k], limit_mm))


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
        phase=phase_grid(ref.n_steps),
        control_dt=CONTROL_DT_S,
    )
    scale = obj.scale if obj.paper_form else None
    return grasp_metrics(view, obj.size, LIFT_HEIGHT_M, tl.close_end, tl.lift_start, tl.lift_end, scale)
