"""Trainer throughput, side by side in one run on this machine:

- the raw simulation ceiling: the same batched stepping (the default's 32 environments in 2
  shards, each stepped by a thread, as the trainer steps them) with a constant action, no
  policy;
- the same batch stepped in one thread alone (what the second thread adds);
- MimicGrasp's PPO end to end (collection + learning) on the same environments;
- Stable-Baselines3 PPO on the same environment (a gymnasium wrapper of the core), same
  network, same batch, SubprocVecEnv (one process per environment, SB3's multi-core way).

With ``--before DIR`` (e.g. ``git archive <commit> | tar -x -C DIR``, its compiled step
copied in): instead, the ceiling, MimicGrasp's PPO and its distillation (the default chain's
stage) for the code of DIR and of this tree, in turns (processes of their own, DIR's parts
first on the path), and their ratios: the trainer's throughput before and after a change.

Run: .venv/bin/pip install -e '.[bench]' && .venv/bin/python bench/trainer.py [--updates 4]
     .venv/bin/python bench/trainer.py --before /tmp/base [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess  # this interpreter on this project's own code  # nosec B404
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from mimicgrasp.core import env
from mimicgrasp.core.hand import MAX_DOF_SPEED
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.observation import OBS_SIZE, layout_named
from mimicgrasp.trainer.config import PRESETS
from mimicgrasp.trainer.train import train
from mimicgrasp.trainer.vecenv import VecEnv, _Shard

NUM_ENVS = PRESETS["ours"][1].num_envs
T = 180  # one episode


def ceiling(updates: int) -> float:
    cfg = PRESETS["ours"][1]
    action = np.full((NUM_ENVS, N_DOFS), 0.3)
    with VecEnv(NUM_ENVS, 2, cfg.task, cfg.setting, 0) as vec:
        vec.reset()
        t0 = time.perf_counter()
        for _ in range(updates * T):
            vec.step(action)
        return updates * T * NUM_ENVS / (time.perf_counter() - t0)


def one_thread(updates: int) -> float:
    cfg = PRESETS["ours"][1]
    seeds = np.random.SeedSequence(0).spawn(NUM_ENVS)
    shard = _Shard(seeds, cfg.task, cfg.setting, layout_named(cfg.obs_layout))
    shard.reset()
    action = np.full((NUM_ENVS, N_DOFS), 0.3)
    t0 = time.perf_counter()
    for _ in range(updates * T):
        shard.step(action)
    return updates * T * NUM_ENVS / (time.perf_counter() - t0)


def ours(updates: int, preset: str = "ours") -> float:
    """Collection and learning, steady state: from the end of the first update to the end of
    the last, as the run's own log times them (process start-up and scene compilation, paid
    once per run, excluded like the other figures exclude theirs)."""
    import csv

    with tempfile.TemporaryDirectory() as tmp:
        cfg = replace(
            PRESETS[preset][1],
            out_dir=tmp,
            total_steps=(updates + 1) * T * NUM_ENVS,
            max_minutes=0.0,
            progress=False,
            init_from="",
        )
        run = train(cfg)
        rows = list(csv.DictReader((run / "log.csv").open()))
    first, last = rows[0], rows[-1]
    return (int(last["env_steps"]) - int(first["env_steps"])) / (
        float(last["wall_s"]) - float(first["wall_s"])
    )


class GraspGymEnv:
    """The core environment behind gymnasium's interface, for SB3 (benchmark only)."""

    def __init__(self) -> None:
        import gymnasium as gym

        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_SIZE,), np.float32)
        self.action_space = gym.spaces.Box(-MAX_DOF_SPEED, MAX_DOF_SPEED, (N_DOFS,), np.float32)
        self.metadata: dict[str, Any] = {}
        self.render_mode = None
        self.spec = None
        self.rng = np.random.default_rng(0)
        self.state: env.EnvState | None = None

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        shape = str(self.rng.choice(["sphere", "cube", "cylinder"]))
        self.state, obs = env.reset(self.rng, ObjectSpec(shape, round(float(self.rng.uniform(0.3, 1.25)), 2)))
        return obs.astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.state is None:
            raise RuntimeError("call reset before step")
        res = env.step(self.state, np.asarray(action, dtype=np.float64))
        return res.obs.astype(np.float32), res.reward, res.done, False, {}

    def close(self) -> None:
        return None


def _make_gym() -> Any:
    import gymnasium as gym

    class Wrapped(GraspGymEnv, gym.Env):  # type: ignore[misc]
        pass

    return Wrapped()


def sb3(updates: int) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = make_vec_env(_make_gym, n_envs=NUM_ENVS, vec_env_cls=SubprocVecEnv, seed=0)
    model = PPO(
        "MlpPolicy",
        vec,
        n_steps=T,
        batch_size=T * NUM_ENVS // 4,
        n_epochs=5,
        policy_kwargs={"net_arch": [256, 256]},
        device="cpu",
        verbose=0,
        seed=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=updates * T * NUM_ENVS)
    rate = updates * T * NUM_ENVS / (time.perf_counter() - t0)
    vec.close()
    return rate


CEILING = "ceiling (the trainer's 2 workers, constant action)"
ONE = "1 thread, constant action"
OURS = "MimicGrasp PPO, collection + learning"
SB3 = "Stable-Baselines3 PPO, SubprocVecEnv"


def measure(updates: int) -> dict[str, float]:
    import torch

    torch.set_num_threads(1)
    return {
        CEILING: ceiling(updates),
        ONE: one_thread(updates),
        OURS: ours(updates),
        SB3: sb3(updates),
    }


def report(rates: dict[str, float]) -> list[str]:
    lines = [f"{name:48s} {rate:8.0f} env-steps/s" for name, rate in rates.items()]
    return [
        f"{NUM_ENVS} environments, {T}-step episodes",
        *lines,
        f"MimicGrasp PPO / SB3 PPO: {rates[OURS] / rates[SB3]:.2f}x",
        f"MimicGrasp PPO / simulation ceiling: {rates[OURS] / rates[CEILING]:.0%}",
        f"2 worker threads / 1 thread: {rates[CEILING] / rates[ONE]:.2f}x",
    ]


DISTIL = "MimicGrasp distillation (general-distil), collection + learning"


def throughput(updates: int) -> dict[str, float]:
    """The figures that ``--before`` compares, in this process's code."""
    return {CEILING: ceiling(updates), OURS: ours(updates), DISTIL: ours(updates, "general-distil")}


def side_by_side(before: Path, updates: int, rounds: int) -> list[str]:
    """``throughput`` for the code of ``before`` and of this tree, in turns, ``rounds`` times
    each; the best of each, and after over before."""
    here = Path(__file__).resolve()
    trees = {"before": before.resolve(), "after": here.parents[1]}
    best: dict[str, dict[str, float]] = {k: {} for k in trees}
    for _ in range(rounds):
        for name, tree in trees.items():
            path = os.pathsep.join(str(tree / part) for part in ("core", "trainer", "server", "client"))
            code = (
                f"import json, sys; sys.path.insert(0, {str(here.parent)!r}); import trainer; "
                f"print(json.dumps(trainer.throughput({updates})))"
            )
            out = subprocess.run(  # this interpreter and our own module, no shell  # nosec B603
                [sys.executable, "-c", code],
                env={**os.environ, "PYTHONPATH": path},
                cwd=tree,
                capture_output=True,
                text=True,
                check=True,
            )
            for key, rate in json.loads(out.stdout.strip().splitlines()[-1]).items():
                best[name][key] = max(best[name].get(key, 0.0), rate)
    lines = [f"{NUM_ENVS} environments, {T}-step episodes; best of {rounds} rounds in turns"]
    for key in best["after"]:
        b, a = best["before"][key], best["after"][key]
        lines.append(f"{key:66s} before {b:6.0f}, after {a:6.0f} env-steps/s: {a / b:.2f}x")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--updates", type=int, default=4, help="updates (episodes per environment) per measurement"
    )
    ap.add_argument("--before", type=Path, help="a tree of the earlier code, measured in turns with this")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of --before")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores")
    if args.before:
        lines = side_by_side(args.before, args.updates, args.rounds)
    else:
        lines = report(measure(args.updates))
    for line in lines:
        print(line)


if __name__ == "__main__":
    main()
