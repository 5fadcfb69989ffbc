"""Physics cuts measured one by one against speed and quality (docs/DESIGN.md "Physics cost").

Each cut is a change to the compiled scene (its options, a geom's collision bits or condim).
For each, side by side in one run:

- speed: the CPU time of one closed-loop episode of the default policy (policy, physics,
  sensing) on three cells (sphere 0.75, cube 1.0, cylinder 0.3), the cuts taking turns
  round by round (these shared cores drift by tens of percent within a minute), the least
  of the rounds, and that over ``before`` (the physics as it was before these cuts);
- quality: the default policy on the target cells of ``mimicgrasp-eval`` (evaluate.TARGET_GROUPS:
  the paper's cells and the hands), mean Sim, hold success and worst penetration per group,
  and any diverged episode.

The cuts act on the scene that ``scene.build_scene`` makes today, so ``current`` is what ships
and ``before`` restores the settings that these cuts replaced.

Run: .venv/bin/python bench/physics_cuts.py [--episodes 3] [--rounds 5] [--cuts before current ...]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import functools
import multiprocessing as mp
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from mimicgrasp.core import env, scene
from mimicgrasp.core.config import CONTROL_DT_S
from mimicgrasp.core.errors import SimulationDiverged
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import PHYSICS_KEYS, OnnxPolicy
from mimicgrasp.core.rollout import rollout
from mimicgrasp.trainer.evaluate import TARGET_GROUPS, hand_of

Cut = Callable[[mujoco.MjModel], None]


def _opt(**values: float) -> Cut:
    def apply(m: mujoco.MjModel) -> None:
        for key, v in values.items():
            setattr(m.opt, key, v)

    return apply


def _geom(name: str, **values: float) -> Cut:
    """Set geom ``name``'s fields (``solref0``: its contacts' time constant)."""

    def apply(m: mujoco.MjModel) -> None:
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        for key, v in values.items():
            if key == "solref0":
                m.geom_solref[g, 0] = v
            else:
                getattr(m, f"geom_{key}")[g] = v

    return apply


def _table_condim3(m: mujoco.MjModel) -> None:
    """The object's contact with the table at condim 3 (no torsional friction), its others
    at the object's condim 4: the table takes precedence over the object (priority 2 > 1)
    with the object's own contact parameters, so only the condim differs."""
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
    m.geom_priority[table] = m.geom_priority[obj] + 1
    m.geom_condim[table] = 3
    m.geom_solref[table] = m.geom_solref[obj]
    m.geom_solimp[table] = m.geom_solimp[obj]
    m.geom_friction[table] = m.geom_friction[obj]


def _sleep(m: mujoco.MjModel) -> None:
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)


def _both(*cuts: Cut) -> Cut:
    def apply(m: mujoco.MjModel) -> None:
        for c in cuts:
            c(m)

    return apply


# The settings before these cuts: dense Jacobians (MuJoCo's choice for this model), a 2 ms
# step (10 a control step), and object contacts that mix the object's parameters (a 4 ms
# time constant) 1:1 with a finger's or the table's (MuJoCo's defaults: 20 ms), 12 ms in all.
SPARSE = _opt(jacobian=int(mujoco.mjtJacobian.mjJAC_SPARSE))
MIXED_CONTACTS = _geom("object", priority=0, solref0=0.004)
BEFORE = _both(_opt(jacobian=int(mujoco.mjtJacobian.mjJAC_DENSE), timestep=0.002), MIXED_CONTACTS)
STEP_2MS = _both(SPARSE, _opt(timestep=0.002), MIXED_CONTACTS)  # the first cut kept, alone
CUTS: dict[str, Cut] = {
    "before": BEFORE,
    "current": lambda m: None,
    # solver settings, each alone on top of "before"
    "ls_iterations 5": _both(BEFORE, _opt(ls_iterations=5)),
    "ls_iterations 10": _both(BEFORE, _opt(ls_iterations=10)),
    "sparse jacobian": _both(BEFORE, SPARSE),
    "tolerance 1e-6": _both(BEFORE, _opt(tolerance=1e-6)),
    "iterations 10": _both(BEFORE, _opt(iterations=10)),
    "pyramidal cone": _both(BEFORE, _opt(cone=int(mujoco.mjtCone.mjCONE_PYRAMIDAL))),
    "impratio 1": _both(BEFORE, _opt(impratio=1.0)),
    "CG solver": _both(BEFORE, _opt(solver=int(mujoco.mjtSolver.mjSOL_CG))),
    # pair filters and geoms
    "no hand-table contact": _both(BEFORE, _geom("table", conaffinity=2)),
    "object condim 3": _both(BEFORE, _geom("object", condim=3)),
    # bodies at rest
    "sleep": _both(BEFORE, _sleep),
    # the timestep (the same 20 ms control step, fewer physics steps in it), on top of sparse
    # Jacobians; a contact's time constant is at least twice the step (MuJoCo's refsafe)
    "sparse, 2 ms x 10": STEP_2MS,
    "sparse, 4 ms x 5": _both(STEP_2MS, _opt(timestep=0.004)),
    "sparse, 4 ms x 5, object's contacts": _both(SPARSE, _opt(timestep=0.004)),  # = current
    "sparse, 5 ms x 4, object's contacts": _both(SPARSE, _opt(timestep=0.005)),
    "sparse, 10 ms x 2, object's contacts": _both(SPARSE, _opt(timestep=0.010)),
    # on top of what ships
    "current + ls_tolerance 0.1": _opt(ls_tolerance=0.1),
    "current + impratio 5": _opt(impratio=5.0),
    "current + no hand-table contact": _geom("table", conaffinity=2),
    "current + table contact condim 3": _table_condim3,
    "current + object condim 3": _geom("object", condim=3),
    "current + impratio 3": _opt(impratio=3.0),
    "current + PGS solver": _opt(solver=int(mujoco.mjtSolver.mjSOL_PGS)),
    "current + iterations 4": _opt(iterations=4),
    "current + Euler integrator": _opt(integrator=int(mujoco.mjtIntegrator.mjINT_EULER)),
    "current + tolerance 1e-5": _opt(tolerance=1e-5),
}


_CUT: Cut | None = None  # the cut this process applies (set before the pool forks)


@functools.cache
def _cut_scene(hand: HandSpec, obj: ObjectSpec) -> scene.Scene:
    base = _ORIGINAL_BUILD(hand, obj)
    m = copy.copy(base.model)
    if _CUT is not None:
        _CUT(m)
    return dataclasses.replace(base, model=m)


_ORIGINAL_BUILD = scene.build_scene
_LAST: list[env.EnvState] = []
_ORIGINAL_RESET = env.reset


def _recording_reset(*args: Any, **kwargs: Any) -> tuple[env.EnvState, np.ndarray]:
    state, obs = _ORIGINAL_RESET(*args, **kwargs)
    _LAST[:] = [state]
    return state, obs


def _episode(job: tuple[str, float, str, int]) -> tuple[str, float, str, float, float, float, float, bool]:
    """(shape, scale, hand, seed) -> the cell, Sim, hold, penetration mm, mj_step s, diverged."""
    shape, scale, hand, seed = job
    policy = _policy()
    try:
        m = rollout(policy, ObjectSpec(shape, scale), hand_of(hand), seed=seed, reward=False).metrics
    except SimulationDiverged:
        return shape, scale, hand, 0.0, 0.0, 0.0, 0.0, True
    t = float(_LAST[0].data.timer[mujoco.mjtTimer.mjTIMER_STEP].duration)
    return shape, scale, hand, m.sim, float(m.hold_success), m.max_penetration_mm, t, False


@functools.lru_cache(maxsize=1)
def _policy() -> OnnxPolicy:
    # the cuts change the physics step under the policy on purpose: its own is not checked
    path = os.environ.get("MIMICGRASP_CUTS_POLICY", "policies/default.onnx")
    return OnnxPolicy(path, unchecked=PHYSICS_KEYS)


def _install(cut: Cut) -> None:
    global _CUT
    _CUT = cut
    probe = copy.copy(_ORIGINAL_BUILD(HandSpec(), ObjectSpec()).model)
    cut(probe)
    # The control step stays 20 ms: a cut of the timestep takes fewer physics steps a control
    # step (env reads SUBSTEPS when it builds an episode's compiled step).
    setattr(env, "SUBSTEPS", round(CONTROL_DT_S / probe.opt.timestep))  # noqa: B010
    _cut_scene.cache_clear()
    # rollout() calls env.reset, which calls env's build_scene: both swapped in this process.
    setattr(env, "build_scene", _cut_scene)  # noqa: B010
    setattr(env, "reset", _recording_reset)  # noqa: B010


@dataclass
class CutResult:
    groups: dict[str, tuple[float, float, float]]  # target group -> Sim, hold, worst pen mm
    diverged: int
    episodes: int


def measure(cut: Cut, episodes: int, workers: int) -> CutResult:
    _install(cut)
    jobs = [
        (s, lam, h, k) for group in TARGET_GROUPS.values() for (s, lam, h) in group for k in range(episodes)
    ]
    jobs = list(dict.fromkeys(jobs))
    with mp.get_context("fork").Pool(workers) as pool:
        rows = pool.map(_episode, jobs, chunksize=4)
    by_cell: dict[tuple[str, float, str], list[tuple[Any, ...]]] = {(r[0], r[1], r[2]): [] for r in rows}
    for r in rows:
        by_cell[(r[0], r[1], r[2])].append(r)
    groups = {}
    for name, cells in TARGET_GROUPS.items():
        rs = [r for c in cells for r in by_cell[c]]
        groups[name] = (
            float(np.mean([r[3] for r in rs])),
            float(np.mean([r[4] for r in rs])),
            float(max(r[5] for r in rs)),
        )
    return CutResult(groups, sum(r[7] for r in rows), len(rows))


SPEED_CELLS = (ObjectSpec("sphere", 0.75), ObjectSpec("cube", 1.0), ObjectSpec("cylinder", 0.3))


def speed(names: list[str], rounds: int) -> dict[str, float]:
    """CPU seconds of this thread per closed-loop episode of each cut (a served grasp's cost
    but the HTTP: policy, physics, sensing), the least over ``rounds`` interleaved rounds;
    CPU time, not wall time, so that another process taking the core does not count. An
    episode that diverges counts up to its divergence."""
    best = dict.fromkeys(names, float("inf"))
    for _ in range(rounds):
        for name in names:
            _install(CUTS[name])
            total = 0.0
            for obj in SPEED_CELLS:
                t0 = time.thread_time()
                with contextlib.suppress(SimulationDiverged):  # counted up to where it broke
                    rollout(_policy(), obj, seed=0, reward=False)
                total += time.thread_time() - t0
            best[name] = min(best[name], total / len(SPEED_CELLS))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3, help="episodes per target cell (0: speed only)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the speed figure")
    ap.add_argument("--cuts", nargs="+", default=list(CUTS), choices=list(CUTS))
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; MuJoCo {mujoco.__version__}")
    names = list(dict.fromkeys(["before", *args.cuts]))
    results = {}
    t0 = time.perf_counter()
    for name in names if args.episodes > 0 else []:
        results[name] = measure(CUTS[name], args.episodes, args.workers)
    fast = speed(names, args.rounds)
    base = fast["before"]
    head = "| cut | CPU ms / episode | vs before | " + " | ".join(
        f"{g}: Sim / hold / pen" for g in TARGET_GROUPS
    )
    print(f"{args.episodes} episodes a target cell, {time.perf_counter() - t0:.0f} s\n")
    print(head + " | diverged |")
    print("|---" * (len(TARGET_GROUPS) + 4) + "|")
    for name in names:
        cost = f"{fast[name] * 1e3:.1f} | {fast[name] / base:.2f}x"
        r = results.get(name)
        if r is None:
            print(f"| {name} | {cost} |" + " – |" * (len(TARGET_GROUPS) + 1))
            continue
        cells = " | ".join(f"{s:.1%} / {h:.0%} / {p:.1f}" for s, h, p in r.groups.values())
        print(f"| {name} | {cost} | {cells} | {r.diverged} / {r.episodes} |")


if __name__ == "__main__":
    main()
