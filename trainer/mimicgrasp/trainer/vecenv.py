"""Batched environments over the shared core (``mimicgrasp.core.env``), never a copy of it.

Environments are split into shards, each stepped by a thread of the trainer's process: the
compiled step (physics, sensing, observation, reward and the episode's record) runs without
the GIL, and what is left between steps is a few microseconds of Python, so threads use the
cores without the pipes and copies of worker processes (bench/trainer.py measures both).
Episodes have a fixed length, so every environment finishes together: one update collects
exactly one episode from each.

The next episode of every environment is prepared while the current one runs (its object,
hand and approach drawn, its scene built and reset: about 10 ms of Python each), in one
background thread that works while the shards are in the compiled step (the GIL free), so
that the episodes' endings, all at one step, do not hold the shards up one after another.
Each environment draws from its own generator in the same order either way, so a run is
the same, bit for bit, with and without it (``prefetch``).

An episode whose physics breaks (``SimulationDiverged``, or MuJoCo's own fatal error,
``SimulationFailed``) ends there: that step is terminal with the lowest reward a step can
have, the environment starts its next episode, and the batch counts the failure. A failure
therefore costs one episode, not the run. Any other error in a shard reaches the trainer as
a RuntimeError naming the shard, with its traceback.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from mimicgrasp.core import env
from mimicgrasp.core.approach import Approach, plan
from mimicgrasp.core.errors import InvalidObjectError
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.objects import MESH, SIZED_SHAPES, ObjectSpec
from mimicgrasp.core.observation import Layout, layout_named
from mimicgrasp.core.reference import Reference, load_default_reference
from mimicgrasp.core.reward import TERM_NAMES, TERM_RANGES
from mimicgrasp.core.rollout import EpisodeRecorder, episode_metrics

from .config import TaskConfig, episode_setting

# A step's terms are reward.TERM_NAMES' (a test keeps TERM_RANGES equal to what
# reward_terms returns), logged as reward/<name>: none missing from the log.
# The reward of the step at which an episode's physics broke: the lowest a step can earn.
FAILURE_REWARD = TERM_RANGES["total"][0]


def sample_sized(rng: np.random.Generator, task: TaskConfig, offset: tuple[float, float]) -> ObjectSpec:
    """A sized primitive of ``task``'s ranges: shape uniform over objects.SIZED_SHAPES, each
    extent log-uniform in ``sized_extent_range`` (rounded to 1 mm, so scenes are reused),
    upright or lying on its side, at a yaw uniform in [-1.5, 1.5] rad (rounded to 0.05), which
    with the shapes' symmetry covers every heading."""
    shape = str(rng.choice(list(SIZED_SHAPES)))
    lo, hi = np.log(task.sized_extent_range)
    ext = np.round(np.exp(rng.uniform(lo, hi, 3)), 3)
    forms: dict[str, dict[str, Any]] = {
        "box": {"size_xyz": tuple(float(v) for v in ext)},
        "ellipsoid": {"size_xyz": tuple(float(v) for v in ext)},
        "sphere": {"radius": float(ext[0]) / 2},
        "cylinder": {"radius": float(ext[0]) / 2, "height": float(ext[2])},
        # A capsule's height is end to end: more than its diameter.
        "capsule": {"radius": float(ext[0]) / 2, "height": float(max(ext[0] + 0.005, ext[2]))},
    }
    fields = forms[shape]
    lying = bool(rng.random() < task.lying_share)
    yaw = round(float(rng.uniform(-1.5, 1.5)) / 0.05) * 0.05
    # Lying: 90 degrees about world X, (x, y, z, w); the yaw then turns it on the table.
    orientation = (float(np.sin(np.pi / 4)), 0.0, 0.0, float(np.cos(np.pi / 4))) if lying else None
    return ObjectSpec(shape, offset=offset, yaw=round(yaw, 6), orientation=orientation, **fields)


def sample_procedural(rng: np.random.Generator, task: TaskConfig, offset: tuple[float, float]) -> ObjectSpec:
    """A procedural object (shapes.py: a random hull, a superquadric or a compound, drawn
    uniformly), its longest extent within ``sized_extent_range``, upright at a uniform yaw."""
    from .shapes import KINDS, draw  # the mesh form's registry lives in the worker

    for _ in range(8):  # a draw whose thinnest extent falls under the object limits is redrawn
        asset = draw(rng, str(rng.choice(list(KINDS))), task.sized_extent_range)
        yaw = round(float(rng.uniform(-1.5, 1.5)) / 0.05) * 0.05
        try:
            return ObjectSpec(shape=MESH, mesh=asset.id, offset=offset, yaw=round(yaw, 6))
        except InvalidObjectError:
            continue
    raise RuntimeError(f"no procedural object within the limits in 8 draws of {task.sized_extent_range}")


def sample_task(rng: np.random.Generator, task: TaskConfig) -> tuple[ObjectSpec, HandSpec, Approach | None]:
    """One episode's object, hand and wrist approach (None: today's from above)."""
    shape = str(rng.choice(list(task.shapes)))
    lo, hi = task.scale_range
    scale = round(float(rng.uniform(lo, hi)) / task.scale_step) * task.scale_step
    offset = tuple(float(v) for v in rng.uniform(-task.offset_jitter_m, task.offset_jitter_m, 2))
    where = (round(offset[0], 3), round(offset[1], 3))
    # Each share is drawn only when it is set, so that runs without it keep their draws.
    if task.procedural_share and rng.random() < task.procedural_share:
        obj = sample_procedural(rng, task, where)
    elif task.sized_share and rng.random() < task.sized_share:
        obj = sample_sized(rng, task, where)
    else:
        obj = ObjectSpec(shape, round(scale, 6), offset=where)
    hand = HandSpec()
    if rng.random() < task.hand_randomisation:
        flo, fhi = task.finger_scale_range
        if task.uniform_hand_share and rng.random() < task.uniform_hand_share:
            hand = HandSpec.from_scale(round(float(rng.uniform(flo, fhi)), 2))
        else:
            hand = HandSpec.from_scale([round(float(v), 2) for v in rng.uniform(flo, fhi, 5)])
    approach = None
    if task.approach_share and rng.random() < task.approach_share:
        options = plan(obj, hand, "auto")[: task.approach_candidates]  # not its nudges (candidates)
        approach = options[int(rng.integers(len(options)))]
    return obj, hand, approach


@dataclass
class Batch:
    """One control step of every environment."""

    obs: np.ndarray  # float32 [N, layout size]
    reward: np.ndarray  # float32 [N]
    done: np.ndarray  # bool [N]
    terms: np.ndarray  # float32 [N, len(TERM_NAMES)]
    episodes: list[dict[str, float]]  # metrics of the episodes that ended at this step
    failures: int = 0  # episodes whose physics broke at this step (done, not in ``episodes``)


_TOTAL = TERM_NAMES.index("total")


_Episode = tuple[env.EnvState, np.ndarray, EpisodeRecorder, tuple[ObjectSpec, HandSpec]]


class _Shard:
    """The environments one thread steps; ``prefetch``: the thread that prepares each
    environment's next episode (module doc), None to prepare it when it starts."""

    def __init__(
        self,
        seeds: list[np.random.SeedSequence],
        task: TaskConfig,
        setting: str,
        layout: Layout,
        prefetch: ThreadPoolExecutor | None = None,
    ) -> None:
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.task = task
        self.setting = setting
        self.layout = layout
        self.ref: Reference = load_default_reference()
        self.states: list[env.EnvState] = []
        self.recorders: list[EpisodeRecorder] = []
        self.specs: list[tuple[ObjectSpec, HandSpec]] = []
        self._prefetch = prefetch
        self._next: list[Future[_Episode] | None] = [None] * len(seeds)

    def _prepare(self, i: int) -> _Episode:
        """Environment ``i``'s next episode, drawn from its own generator."""
        obj, hand, approach = sample_task(self.rngs[i], self.task)
        setting = episode_setting(self.task, self.setting, obj.size_factor)
        state, obs = env.reset(
            self.rngs[i], obj, hand, self.ref, setting, approach=approach, layout=self.layout
        )
        rec = EpisodeRecorder(state.reference.n_steps)
        rec.begin(state, obs)
        return state, obs, rec, (obj, hand)

    def _start(self, i: int) -> np.ndarray:
        ready = self._next[i]
        state, obs, rec, spec = ready.result() if ready is not None else self._prepare(i)
        if self._prefetch is not None:  # the one after this, while this one runs
            self._next[i] = self._prefetch.submit(self._prepare, i)
        if i < len(self.states):
            self.states[i], self.recorders[i], self.specs[i] = state, rec, spec
        else:
            self.states.append(state)
            self.recorders.append(rec)
            self.specs.append(spec)
        return obs

    def reset(self) -> np.ndarray:
        self.states, self.recorders, self.specs = [], [], []
        return np.array([self._start(i) for i in range(len(self.rngs))], dtype=np.float32)

    def step(self, actions: np.ndarray) -> Batch:
        n = len(self.states)
        obs = np.empty((n, self.layout.size), dtype=np.float32)
        done = np.zeros(n, dtype=bool)
        terms = np.empty((n, len(TERM_NAMES)), dtype=np.float32)
        episodes: list[dict[str, float]] = []
        failures = 0
        codes = env.step_batch(self.states, actions, obs, terms)  # one call, the GIL released
        for i, state in enumerate(self.states):
            if codes[i] != 0:  # diverged or failed: a failure, and a new episode
                done[i] = True
                terms[i] = 0.0
                terms[i, _TOTAL] = FAILURE_REWARD
                failures += 1
                obs[i] = self._start(i)
                continue
            self.recorders[i].caught_up(state, True)
            if state.done:
                done[i] = True
                episodes.append(self._summary(i))
                obs[i] = self._start(i)  # the next episode's first observation
        return Batch(obs, terms[:, _TOTAL].copy(), done, terms, episodes, failures)

    def _summary(self, i: int) -> dict[str, float]:
        traj = self.recorders[i].trajectory()
        obj, hand = self.specs[i]
        scales = [v for finger in hand.finger_scale for v in finger]
        m = episode_metrics(traj, obj, self.ref)
        return {
            "env": float(i),  # which environment (of the VecEnv's, once it has offset it)
            "return": float(np.sum(traj.terms["total"])),
            "sim": m.sim,
            "eta": m.eta,
            "hold_success": float(m.hold_success),
            "max_penetration_mm": m.max_penetration_mm,
            "slip_mm": m.slip_mm,
            "mesh": float(obj.shape == MESH),
            "hand_min": float(min(scales)),  # the hand's shortest and longest segment scales
            "hand_max": float(max(scales)),
        }


class VecEnv:
    """``num_envs`` environments in ``num_workers`` shards, each stepped by a thread of this
    process (0 or 1: all in the calling thread), their observations of ``layout``
    (observation.LAYOUTS). The compiled step releases the GIL for the physics, the sensing,
    the reward and the record (env.Kernel.advance), so the shards' steps run in parallel;
    what holds the GIL is the Python between them (docs/DESIGN.md "Physics cost")."""

    def __init__(
        self,
        num_envs: int,
        num_workers: int,
        task: TaskConfig,
        setting: str,
        seed: int,
        layout: str = "paper",
        prefetch: bool = True,
    ) -> None:
        seeds = np.random.SeedSequence(seed).spawn(num_envs)
        self.num_envs = num_envs
        self.n_steps = load_default_reference().n_steps
        splits = np.array_split(np.arange(num_envs), max(1, num_workers))
        lay = layout_named(layout)
        self._prefetch = ThreadPoolExecutor(1, thread_name_prefix="vecenv-next") if prefetch else None
        self._shards = [
            _Shard([seeds[i] for i in part], task, setting, lay, self._prefetch) for part in splits
        ]
        self._bounds = [(int(part[0]), int(part[-1]) + 1) for part in splits]
        n = len(self._shards)
        self._pool = ThreadPoolExecutor(n, thread_name_prefix="vecenv") if n > 1 else None

    def reset(self) -> np.ndarray:
        return np.concatenate(self._run(lambda shard, _: shard.reset(), [None] * len(self._shards)))

    def step(self, actions: np.ndarray) -> Batch:
        if actions.shape != (self.num_envs, N_DOFS):
            raise ValueError(f"expected actions of shape ({self.num_envs}, {N_DOFS}), got {actions.shape}")
        split = [actions[a:b] for a, b in self._bounds]
        parts: list[Batch] = self._run(lambda shard, a: shard.step(a), split)
        if len(parts) == 1:
            return parts[0]
        for p, (a, _) in zip(parts, self._bounds, strict=True):
            for e in p.episodes:
                e["env"] += a
        return Batch(
            obs=np.concatenate([p.obs for p in parts]),
            reward=np.concatenate([p.reward for p in parts]),
            done=np.concatenate([p.done for p in parts]),
            terms=np.concatenate([p.terms for p in parts]),
            episodes=[e for p in parts for e in p.episodes],
            failures=sum(p.failures for p in parts),
        )

    def _run(self, work: Callable[[_Shard, Any], Any], args: list[Any]) -> list[Any]:
        """``work`` on every shard (in the pool's threads), results in order; the first
        shard's error raised as a RuntimeError naming it, with its traceback."""
        pool, jobs = self._pool, list(zip(self._shards, args, strict=True))
        futures = [pool.submit(work, *job) for job in jobs] if pool is not None else []
        out = []
        for k, job in enumerate(jobs):
            try:
                out.append(futures[k].result() if futures else work(*job))
            except Exception as exc:  # any error: to the trainer, naming the shard
                detail = "".join(traceback.format_exception(exc))
                raise RuntimeError(f"environment worker {k} failed:\n{detail}") from exc
        return out

    def close(self) -> None:
        for pool in (self._pool, self._prefetch):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> VecEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
