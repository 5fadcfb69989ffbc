"""Physics cuts measured one by one against speed and quality (docs/DESIGN.md "Physics cost").

Each cut is a change to the compiled scene (its options, a geom's collision bits or condim).
For each, side by side in one run:

- speed: mj_step's own time (``MjData.timer``) over every closed-loop episode of the quality
  grid, per episode, and over that of ``before`` (the physics as it was before these cuts);
- quality: the default policy on the target cells of ``mimicgrasp-eval`` (evaluate.TARGET_GROUPS:
  the paper's cells and the hands), mean Sim, hold success and worst penetration per group,
  and any diverged episode.

The cuts act on the scene that ``scene.build_scene`` makes today, so ``current`` is what ships
and ``before`` restores the settings that these cuts replaced.

Run: .venv/bin/python bench/physics_cuts.py [--episodes 3] [--cuts before current ls5 ...]
"""

from __future__ import annotations

import argparse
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
from mimicgrasp.core.errors import SimulationDiverged
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import rollout
from mimicgrasp.trainer.evaluate import TARGET_GROUPS, hand_of

Cut = Callable[[mujoco.MjModel], None]


def _opt(**values: float) -> Cut:
    def apply(m: mujoco.MjModel) -> None:
        for key, v in values.items():
            setattr(m.opt, key, v)

    return apply


def _geom(name: str, **values: int) -> Cut:
    def apply(m: mujoco.MjModel) -> None:
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        for key, v in values.items():
            getattr(m, f"geom_{key}")[g] = v

    return apply


def _sleep(m: mujoco.MjModel) -> None:
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)


def _both(*cuts: Cut) -> Cut:
    def apply(m: mujoco.MjModel) -> None:
        for c in cuts:
            c(m)

    return apply


# The settings before these cuts (config.SolverConfig as it was): dense Jacobians, 20
# line-search iterations.
BEFORE = _opt(jacobian=int(mujoco.mjtJacobian.mjJAC_DENSE), ls_iterations=20, tolerance=1e-8)
CUTS: dict[str, Cut] = {
    "before": BEFORE,
    "current": lambda m: None,
    # solver settings, each alone on top of "before"
    "ls_iterations 5": _both(BEFORE, _opt(ls_iterations=5)),
    "ls_iterations 10": _both(BEFORE, _opt(ls_iterations=10)),
    "sparse jacobian": _both(BEFORE, _opt(jacobian=int(mujoco.mjtJacobian.mjJAC_SPARSE))),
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
    return OnnxPolicy(os.environ.get("MIMICGRASP_CUTS_POLICY", "policies/default.onnx"))


def _install(cut: Cut) -> None:
    global _CUT
    _CUT = cut
    _cut_scene.cache_clear()
    # rollout() calls env.reset, which calls env's build_scene: both swapped in this process.
    setattr(env, "build_scene", _cut_scene)  # noqa: B010
    setattr(env, "reset", _recording_reset)  # noqa: B010


@dataclass
class CutResult:
    groups: dict[str, tuple[float, float, float]]  # target group -> Sim, hold, worst pen mm
    step_s: float  # mj_step seconds per episode (diverged ones left out)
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
    ok = [r for r in rows if not r[7]]
    return CutResult(groups, float(np.mean([r[6] for r in ok])), sum(r[7] for r in rows), len(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3, help="episodes per target cell")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cuts", nargs="+", default=list(CUTS), choices=list(CUTS))
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; MuJoCo {mujoco.__version__}")
    names = list(dict.fromkeys(["before", *args.cuts]))
    results = {}
    t0 = time.perf_counter()
    for name in names:
        results[name] = measure(CUTS[name], args.episodes, args.workers)
    base = results["before"].step_s
    head = "| cut | mj_step ms / episode | vs before | " + " | ".join(
        f"{g}: Sim / hold / pen" for g in TARGET_GROUPS
    )
    print(f"{args.episodes} episodes a target cell, {time.perf_counter() - t0:.0f} s\n")
    print(head + " | diverged |")
    print("|---" * (len(TARGET_GROUPS) + 4) + "|")
    for name, r in results.items():
        cells = " | ".join(f"{s:.1%} / {h:.0%} / {p:.1f}" for s, h, p in r.groups.values())
        speed = f"{r.step_s * 1e3:.1f} | {r.step_s / base:.2f}x"
        print(f"| {name} | {speed} | {cells} | {r.diverged} / {r.episodes} |")


if __name__ == "__main__":
    main()
