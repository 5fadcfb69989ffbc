"""Simulation-core figures: physics cost in contact, environment throughput on one core,
and the two baselines on 3 shapes x 5 scales (10 episodes a cell, as the paper).

Run: .venv/bin/python bench/core.py [--episodes 10]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import mujoco
import numpy as np

from mimicgrasp.core import env
from mimicgrasp.core.baselines import CurlUntilContactPolicy, ReplayPolicy
from mimicgrasp.core.config import SUBSTEPS
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.objects import SHAPES, ObjectSpec
from mimicgrasp.core.rollout import rollout
from mimicgrasp.core.scene import build_scene
from mimicgrasp.core.wrist import wrist_offsets

SCALES = (0.3, 0.5, 0.75, 1.0, 1.2)


def physics_in_contact(repeats: int = 2000) -> tuple[float, int]:
    """µs per mj_step with the curl baseline's hand closed on the median sphere."""
    obj = ObjectSpec("sphere", 0.75)
    state, obs = env.reset(np.random.default_rng(0), obj)
    pol = CurlUntilContactPolicy()
    pol.reset()
    while state.t < 90:  # closed and holding, before the lift
        obs = env.step(state, pol.act(obs)).obs
    m, d = state.scene.model, state.data
    t0 = time.perf_counter()
    for _ in range(repeats):
        mujoco.mj_step(m, d)
    return (time.perf_counter() - t0) / repeats * 1e6, int(d.ncon)


def env_steps_per_second(episodes: int = 20, layout: str = "paper") -> float:
    """Control steps per second on one core, constant action (no policy cost), with the
    observation of ``layout`` (observation.LAYOUTS)."""
    obj = ObjectSpec("sphere", 0.75)
    action = np.full(N_DOFS, 0.5)
    steps = 0
    t0 = time.perf_counter()
    for k in range(episodes):
        state, _ = env.reset(np.random.default_rng(k), obj, layout=layout)
        while not state.done:
            env.step(state, action)
            steps += 1
    return steps / (time.perf_counter() - t0)


def physics_steps_per_second(episodes: int = 20) -> float:
    """The same control steps as env_steps_per_second, physics alone: 10 mj_step each, the
    same constant action, no sensing, observation or reward (the environment's ceiling)."""
    obj = ObjectSpec("sphere", 0.75)
    steps = 0
    t0 = time.perf_counter()
    for k in range(episodes):
        state, _ = env.reset(np.random.default_rng(k), obj)
        m, d, ref = state.scene.model, state.data, state.reference
        if state.kernel is not None:  # stepped as env.step steps it (in C)
            state.kernel.replay(np.full((ref.n_steps, N_DOFS), 0.5))
            steps += ref.n_steps
            continue
        wrist = wrist_offsets(ref.timeline, ref.n_steps)  # the same scripted wrist as env.step
        d.ctrl[state.scene.finger_act] = 0.5
        for t in range(ref.n_steps):
            d.ctrl[state.scene.wrist_act] = wrist[t + 1]
            mujoco.mj_step(m, d, nstep=SUBSTEPS)
            steps += 1
    return steps / (time.perf_counter() - t0)


def compile_ms(repeats: int = 20) -> float:
    t0 = time.perf_counter()
    for k in range(repeats):
        build_scene.__wrapped__(HandSpec(), ObjectSpec("cube", 0.5 + 0.01 * k))
    return (time.perf_counter() - t0) / repeats * 1e3


def baseline_table(episodes: int) -> None:
    print(f"\nbaselines, mean of {episodes} episodes a cell (penetration: the worst episode)")
    print("| baseline | shape | lambda | Sim | eta | hold success | max penetration mm |")
    print("|---|---|---|---|---|---|---|")
    for name, make in (("replay", ReplayPolicy), ("curl", CurlUntilContactPolicy)):
        for shape in SHAPES:
            for lam in SCALES:
                ms = [rollout(make(), ObjectSpec(shape, lam), seed=s).metrics for s in range(episodes)]
                sim = np.mean([m.sim for m in ms])
                eta = np.mean([m.eta for m in ms])
                hold = np.mean([m.hold_success for m in ms])
                pen = np.max([m.max_penetration_mm for m in ms])
                print(f"| {name} | {shape} | {lam} | {sim:.1%} | {eta:.1%} | {hold:.0%} | {pen:.1f} |")


def figures() -> list[str]:
    us, ncon = physics_in_contact()
    # Alternate the two so that both see the same machine.
    envs, phys, general = [], [], []
    for _ in range(3):
        envs.append(env_steps_per_second(7))
        phys.append(physics_steps_per_second(7))
        general.append(env_steps_per_second(7, "general"))
    e, p, g = float(np.median(envs)), float(np.median(phys)), float(np.median(general))
    return [
        f"scene compile: {compile_ms():.1f} ms",
        f"mj_step with the hand in contact: {us:.1f} us ({ncon} contacts)",
        f"environment, one core: {e:.0f} control steps/s ({SUBSTEPS} physics steps each)",
        f"physics alone, same steps: {p:.0f} control steps/s; environment / physics: {e / p:.0%}",
        f"environment, general observation layout: {g:.0f} control steps/s"
        f" ({(1 / g - 1 / e) * 1e6:+.0f} us a step against the paper layout, {g / e:.0%} of its rate)",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=10)
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} cores, mujoco {mujoco.__version__}")
    for line in figures():
        print(line)
    baseline_table(args.episodes)


if __name__ == "__main__":
    main()
