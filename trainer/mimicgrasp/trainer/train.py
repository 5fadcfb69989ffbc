"""``mimicgrasp-train``: PPO over the batched core environments, top to bottom.

mimicgrasp-train default                  # the default policy: its whole chain, evaluated
mimicgrasp-train general --max-minutes 5  # one stage (a preset), with overrides
mimicgrasp-train paper-imitation --total-steps 500000
mimicgrasp-train ours --resume runs/ours/checkpoint.pt
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mimicgrasp.core.observation import is_prefix, layout_named
from mimicgrasp.core.parallel import available_cores
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.reward import SETTINGS, TERM_NAMES
from mimicgrasp.core.rollout import CLEAN_PENETRATION_MM

from .config import CHAINS, PRESETS, TrainConfig, init_checkpoint, load_teacher, teacher_path
from .model import ActorCritic
from .ppo import gae, ppo_loss
from .vecenv import VecEnv
from .version import code_version


def seed_everything(seed: int) -> None:
    # Environments draw from their own seeded Generators (vecenv.py); this covers the rest.
    random.seed(seed)
    torch.manual_seed(seed)


def build_model(cfg: TrainConfig) -> ActorCritic:
    ref_vel = torch.as_tensor(load_default_reference().velocity, dtype=torch.float32)
    return ActorCritic(ref_vel, cfg.hidden, cfg.residual, cfg.ppo.init_log_std, layout_named(cfg.obs_layout))


class Rollout:
    """One update's worth of experience, [T, N] per field; ``target``: a teacher's actions
    (normalised, as ``u``) in a distillation stage; ``taken``: the actions executed, in the
    same units (``u``, or the teacher's where it acted)."""

    def __init__(self, T: int, N: int, obs_size: int, act_size: int) -> None:
        self.obs = torch.zeros(T, N, obs_size)
        self.u = torch.zeros(T, N, act_size)
        self.target = torch.zeros(T, N, act_size)
        self.taken = torch.zeros(T, N, act_size)
        self.logp = torch.zeros(T, N)
        self.value = torch.zeros(T, N)
        self.reward = torch.zeros(T, N)
        self.done = torch.zeros(T, N)
        self.terms = np.zeros((T, N, len(TERM_NAMES)))


@dataclass
class Teacher:
    """A distillation stage's teacher (TrainConfig.teacher) and its share of the executed
    actions this update (``mix``): it reads the first ``policy.layout.size`` values of the
    student's observation, which are its own layout's (observation.is_prefix)."""

    policy: OnnxPolicy
    mix: float
    rng: np.random.Generator

    @staticmethod
    def of(cfg: TrainConfig) -> Teacher | None:
        if not cfg.teacher:
            return None
        policy = load_teacher(teacher_path(cfg.teacher))
        student = layout_named(cfg.obs_layout)
        if not is_prefix(policy.layout, student):
            raise ValueError(
                f"teacher {cfg.teacher!r} observes the {policy.layout.name} layout, which does not begin "
                f"the student's {student.name} layout: it cannot label the student's states"
            )
        return Teacher(policy, cfg.teacher_mix, np.random.default_rng(cfg.seed))


def collect(
    vec: VecEnv,
    model: ActorCritic,
    obs: np.ndarray,
    buf: Rollout,
    reward_scale: float,
    teacher: Teacher | None = None,
) -> tuple[np.ndarray, list[dict[str, float]], int]:
    """One update's steps into ``buf``: the last observation, the episodes that ended and
    how many episodes' physics broke (vecenv.py). With a ``teacher``, every state gets its
    action as ``buf.target``, and each step executes the teacher's action instead of the
    student's with probability ``teacher.mix``."""
    episodes: list[dict[str, float]] = []
    failures = 0
    for t in range(buf.obs.shape[0]):
        o = torch.as_tensor(obs)
        with torch.no_grad():
            dist, value = model.distribution(o)
            u = dist.sample()
            vel = model.head(o, u)
        buf.taken[t] = u
        if teacher is not None:
            taught = torch.as_tensor(
                teacher.policy.act_batch(obs[:, : teacher.policy.layout.size]), dtype=torch.float32
            )
            buf.target[t] = model.head.inverse(o, taught)
            rows = torch.as_tensor(teacher.rng.random(len(obs)) < teacher.mix)
            vel[rows] = taught[rows]
            buf.taken[t, rows] = buf.target[t, rows]
        batch = vec.step(vel.numpy().astype(np.float64))
        buf.obs[t], buf.u[t], buf.value[t] = o, u, value
        buf.logp[t] = dist.log_prob(u).sum(-1)
        buf.reward[t] = torch.as_tensor(batch.reward) * reward_scale
        buf.done[t] = torch.as_tensor(batch.done, dtype=torch.float32)
        buf.terms[t] = batch.terms
        episodes.extend(batch.episodes)
        failures += batch.failures
        obs = batch.obs
    return obs, episodes, failures


def learn(
    model: ActorCritic,
    opt: torch.optim.Optimizer,
    buf: Rollout,
    last_obs: np.ndarray,
    cfg: TrainConfig,
    actor: bool = True,
) -> dict[str, float]:
    """A PPO update; ``actor=False``: the critic's loss alone (TrainConfig.critic_warmup)."""
    p = cfg.ppo
    with torch.no_grad():
        last_value = model.value(torch.as_tensor(last_obs))
    adv, ret = gae(buf.reward, buf.value, buf.done, last_value, p.gamma, p.gae_lambda)
    flat = {
        "obs": buf.obs.flatten(0, 1),
        "u": buf.u.flatten(0, 1),
        "logp": buf.logp.flatten(),
        "adv": adv.flatten(),
        "ret": ret.flatten(),
    }
    n = flat["obs"].shape[0]
    size = n // p.minibatches
    stats: dict[str, float] = {}
    for _ in range(p.epochs):
        perm = torch.randperm(n)
        for start in range(0, size * p.minibatches, size):
            idx = perm[start : start + size]
            dist, value = model.distribution(flat["obs"][idx])
            loss, stats = ppo_loss(
                dist.log_prob(flat["u"][idx]).sum(-1),
                flat["logp"][idx],
                flat["adv"][idx],
                value,
                flat["ret"][idx],
                dist.entropy().sum(-1),
                p.clip,
                p.value_coef,
                p.entropy_coef,
            )
            if not actor:
                loss = p.value_coef * 0.5 * (value - flat["ret"][idx]).square().mean()
            opt.zero_grad()
            loss.backward()
            # Clipped apart: the value loss's large early gradients would otherwise use up
            # the shared norm and starve the actor.
            torch.nn.utils.clip_grad_norm_([*model.actor.parameters(), model.log_std], p.max_grad_norm)
            torch.nn.utils.clip_grad_norm_(model.critic.parameters(), p.max_grad_norm)
            opt.step()
        if actor and stats["loss/approx_kl"] > p.target_kl:
            break
    stats["policy/std"] = float(model.log_std.detach().exp().mean())
    return stats


def successful_rows(buf: Rollout, episodes: list[dict[str, float]]) -> torch.Tensor:
    """bool [T, N]: the steps of the environments whose whole episode in ``buf`` (it began
    at the update's first step and ended at its last) held clean: within the served physics
    check's CLEAN_PENETRATION_MM (core.rollout.held_clean)."""
    return _whole_episodes(
        buf, episodes, lambda e: e["hold_success"] > 0.5 and e["max_penetration_mm"] <= CLEAN_PENETRATION_MM
    )


def mesh_rows(
    buf: Rollout, episodes: list[dict[str, float]], scales: tuple[float, float] = (0.0, 0.0)
) -> torch.Tensor:
    """bool [T, N]: the steps of the environments whose whole episode in ``buf`` (as
    successful_rows) was on a mesh object (vecenv: the procedural objects), or, given
    ``scales`` (lo, hi) other than (0, 0), by a hand with a segment scale outside them."""
    lo, hi = scales

    def beyond(e: dict[str, float]) -> bool:
        far = (lo, hi) != (0.0, 0.0) and (e.get("hand_min", 1.0) < lo or e.get("hand_max", 1.0) > hi)
        return _on_mesh(e) or far

    return _whole_episodes(buf, episodes, beyond)


def _on_mesh(e: dict[str, float]) -> bool:
    """Whether the episode ``e`` (vecenv's summary) was on a mesh object."""
    return e.get("mesh", 0.0) > 0.5


def _whole_episodes(
    buf: Rollout, episodes: list[dict[str, float]], chosen: Callable[[dict[str, float]], bool]
) -> torch.Tensor:
    """bool [T, N]: every step of the environments whose one episode in ``buf`` began at the
    update's first step, ended at its last and is ``chosen``."""
    T, N = buf.done.shape
    whole = (buf.done[:-1].sum(0) == 0) & (buf.done[-1] > 0)
    pick = torch.zeros(N, dtype=torch.bool)
    for e in episodes:
        if chosen(e):
            pick[int(e["env"])] = True
    return (whole & pick).expand(T, N)


def imitate(
    model: ActorCritic,
    opt: torch.optim.Optimizer,
    buf: Rollout,
    memory: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    cfg: TrainConfig,
    rows: torch.Tensor | None = None,
    own: torch.Tensor | None = None,
) -> dict[str, float]:
    """A distillation update (DAgger): ``buf``'s labelled states join ``memory`` (the last
    cfg.teacher_buffer updates); the actor's mean regresses the teacher's actions and the
    critic the episodes' discounted returns (episodes end together, so nothing bootstraps).
    ``rows`` (bool [T, N]): only those states join with the teacher's labels; ``own`` (bool
    [T, N]): those states join (again), labelled with the actions executed (self-imitation
    beside a teacher)."""
    p = cfg.ppo
    _, ret = gae(buf.reward, buf.value, buf.done, torch.zeros(buf.reward.shape[1]), p.gamma, 1.0)
    keep = torch.ones(buf.done.shape, dtype=torch.bool) if rows is None else rows
    states, labels, rets = [buf.obs[keep]], [buf.target[keep]], [ret[keep]]
    if own is not None:
        states.append(buf.obs[own])
        labels.append(buf.taken[own])
        rets.append(ret[own])
    memory.append((torch.cat(states), torch.cat(labels), torch.cat(rets)))  # (new tensors)
    del memory[: -cfg.teacher_buffer]
    obs, target, returns = (torch.cat(parts) for parts in zip(*memory, strict=True))
    size = buf.obs.shape[0] * buf.obs.shape[1] // p.minibatches
    std = float(model.log_std.detach().exp().mean())
    if obs.shape[0] < size:  # too few successes yet: nothing to learn from
        return {"distil/memory": float(obs.shape[0]), "policy/std": std}
    stats: dict[str, float] = {}
    for _ in range(p.epochs):
        perm = torch.randperm(obs.shape[0])
        for start in range(0, obs.shape[0] - size + 1, size):
            idx = perm[start : start + size]
            z = model.norm(obs[idx])
            action_loss = (model.actor(z) - target[idx]).square().mean()
            loss, stats = action_loss, {"distil/action_mse": action_loss.item()}
            if cfg.imitation_critic:  # its own network: the actor's gradients are the same
                value_loss = 0.5 * (model.critic(z).squeeze(-1) - returns[idx]).square().mean()
                loss = action_loss + p.value_coef * value_loss
                stats["loss/value"] = value_loss.item()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.actor.parameters(), p.max_grad_norm)
            if cfg.imitation_critic:
                torch.nn.utils.clip_grad_norm_(model.critic.parameters(), p.max_grad_norm)
            opt.step()
    stats["distil/memory"] = float(obs.shape[0])
    stats["policy/std"] = float(model.log_std.detach().exp().mean())
    return stats


def _labels(
    cfg: TrainConfig, buf: Rollout, episodes: list[dict[str, float]]
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """A distillation update's ``rows`` and ``own`` (imitate): the teacher's labels on every
    state (on none of a mesh episode's, with own_on_meshes), the episodes' own actions where
    they held (every episode with self_imitation, the mesh episodes with own_on_meshes)."""
    if not (cfg.self_imitation or cfg.own_on_meshes):
        return None, None
    held = successful_rows(buf, episodes)
    if not cfg.own_on_meshes:
        return None, held
    on_mesh = mesh_rows(buf, episodes, cfg.own_beyond_scales)
    return ~on_mesh, held if cfg.self_imitation else held & on_mesh


def summarise(
    update: int,
    steps: int,
    wall: float,
    buf: Rollout,
    episodes: list[dict[str, float]],
    stats: dict[str, float],
    failures: int,
) -> dict[str, float]:
    row: dict[str, float] = {"update": update, "env_steps": steps, "wall_s": round(wall, 2)}
    for i, name in enumerate(TERM_NAMES):
        row[f"reward/{name}"] = float(buf.terms[..., i].mean())
    for key in ("return", "sim", "eta", "hold_success", "max_penetration_mm", "slip_mm"):
        row[f"episode/{key}"] = float(np.mean([e[key] for e in episodes])) if episodes else float("nan")
    on_mesh = [e["hold_success"] for e in episodes if _on_mesh(e)]
    row["episode/mesh_hold_success"] = float(np.mean(on_mesh)) if on_mesh else float("nan")
    row.update(stats)
    row["episode/failures"] = failures  # last: logs written before it have one column fewer
    return row


def save_checkpoint(
    path: Path, model: ActorCritic, opt: torch.optim.Optimizer, update: int, steps: int, wall: float
) -> None:
    torch.save(
        {
            "model": model.state_dict(),
            "opt": opt.state_dict(),
            "update": update,
            "steps": steps,
            "wall": wall,
            "torch_rng": torch.get_rng_state(),
        },
        path,
    )


def check_settings(cfg: TrainConfig) -> None:
    """Refuse, before any work, a reward setting that reward.SETTINGS does not have."""
    named = {
        "setting": cfg.setting,
        "task.pinch_setting": cfg.task.pinch_setting,
        "task.large_setting": cfg.task.large_setting,
    }
    for where, name in named.items():
        if name and name not in SETTINGS:
            raise ValueError(f"{where} must be one of {list(SETTINGS)}, got {name!r}")


def train(cfg: TrainConfig) -> Path:
    """Run one training; returns the run folder (log.csv, checkpoint.pt, config.json)."""
    check_settings(cfg)
    seed_everything(cfg.seed)
    learn_threads = cfg.torch_threads or available_cores()
    run = Path(cfg.out_dir) / cfg.name
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    trained_with = code_version()  # read now: the tree may change before the export
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.ppo.learning_rate, eps=1e-5)
    T = load_default_reference().n_steps
    n_updates = max(1, cfg.total_steps // (T * cfg.num_envs))
    start, steps, wall0 = 0, 0, 0.0
    teacher = Teacher.of(cfg)
    memory: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    init = init_checkpoint(cfg)
    if init is not None and not cfg.resume:
        if not init.exists():
            first = f"mimicgrasp-train {cfg.init_from}" if cfg.init_from in PRESETS else "that run"
            raise FileNotFoundError(
                f"init_from {cfg.init_from!r}: {init} does not exist; train the curriculum's earlier "
                f"stage first ({first}), or pass --init-from ''"
            )
        model.load_state_dict(torch.load(init, weights_only=True)["model"])
    if cfg.ppo.fixed_std > 0:
        model.log_std.data.fill_(math.log(cfg.ppo.fixed_std))
        model.log_std.requires_grad_(False)
    if cfg.resume:
        ck = torch.load(cfg.resume, weights_only=True)  # tensors and numbers only: no pickled code
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        torch.set_rng_state(ck["torch_rng"])
        start, steps, wall0 = ck["update"], ck["steps"], ck["wall"]
    log_path = run / "log.csv"
    writer: Any = None
    t0 = time.perf_counter() - wall0
    bar = _progress(cfg, n_updates, start)
    with (
        VecEnv(cfg.num_envs, cfg.num_workers, cfg.task, cfg.setting, cfg.seed + start, cfg.obs_layout) as vec,
        log_path.open("a", newline="") as log,
    ):
        obs = vec.reset()
        buf = Rollout(T, cfg.num_envs, obs.shape[1], model.log_std.shape[0])
        for update in range(start, n_updates):
            for group in opt.param_groups:  # linear annealing
                group["lr"] = cfg.ppo.learning_rate * (1 - update / n_updates)
            if teacher is not None:  # the teacher's share falls linearly to 0
                teacher.mix = cfg.teacher_mix * (1 - update / max(1, n_updates - 1))
            torch.set_num_threads(1)  # collection: the workers have the cores
            obs, episodes, failures = collect(vec, model, obs, buf, cfg.ppo.reward_scale, teacher)
            torch.set_num_threads(learn_threads)  # learning: the workers wait
            if cfg.self_imitation and teacher is None:
                buf.target.copy_(buf.taken)  # the actions taken, regressed where they succeeded
                stats = imitate(model, opt, buf, memory, cfg, successful_rows(buf, episodes))
            elif teacher is None:
                stats = learn(model, opt, buf, obs, cfg, actor=update >= cfg.critic_warmup)
            else:
                stats = imitate(model, opt, buf, memory, cfg, *_labels(cfg, buf, episodes))
            model.norm.update(buf.obs)  # frozen during an update, refreshed between them
            steps += T * cfg.num_envs
            row = summarise(update + 1, steps, time.perf_counter() - t0, buf, episodes, stats, failures)
            if writer is None:
                writer = _log_writer(log, log_path, list(row))
            writer.writerow(row)
            log.flush()
            bar(row)
            if (update + 1) % cfg.checkpoint_every == 0 or update + 1 == n_updates:
                save_checkpoint(run / "checkpoint.pt", model, opt, update + 1, steps, row["wall_s"])
            if cfg.max_minutes and row["wall_s"] > 60 * cfg.max_minutes:
                save_checkpoint(run / "checkpoint.pt", model, opt, update + 1, steps, row["wall_s"])
                break
    (run / "summary.json").write_text(
        json.dumps(
            {
                "steps": steps,
                "wall_s": time.perf_counter() - t0,
                "machine": f"{platform.machine()}, {_cores()} cores",
                "code_version": trained_with,
            },
            indent=1,
        )
    )
    return run


def _log_writer(log: Any, path: Path, fields: list[str]) -> csv.DictWriter[str]:
    """A new log gets ``fields`` as its header; a resumed one keeps its own header, so that a
    log begun by an older version keeps its columns (the new ones are left out)."""
    if log.tell() == 0:
        writer = csv.DictWriter(log, fieldnames=fields)
        writer.writeheader()
        return writer
    with path.open(newline="") as f:
        header = next(csv.reader(f))
    return csv.DictWriter(log, fieldnames=header, extrasaction="ignore")


def _cores() -> int:
    import os

    return os.cpu_count() or 1


def _progress(cfg: TrainConfig, total: int, start: int) -> Any:
    if not cfg.progress:
        return lambda row: None
    from tqdm import tqdm

    bar = tqdm(total=total, initial=start, desc=cfg.name, unit="upd")

    def show(row: dict[str, float]) -> None:
        bar.update(1)
        bar.set_postfix(
            ret=f"{row['episode/return']:.1f}",
            sim=f"{row['episode/sim']:.2f}",
            eta=f"{row['episode/eta']:.3f}",
            hold=f"{row['episode/hold_success']:.2f}",
            r_rho=f"{row['reward/r_rho']:.3f}",
        )

    return show


def train_chain(name: str, out_dir: str, episodes: int = 10, workers: int = 2) -> Path:
    """Train chain ``name`` of config.CHAINS stage after stage in ``out_dir``, export its last
    stage as ``<out_dir>/<name>/<name>.onnx`` with every stage's steps and minutes in its
    metadata, then evaluate it there (mimicgrasp-eval: EVAL.md, figures, the model card).
    Returns the policy's path."""
    from . import evaluate
    from .export import export_chain, export_run

    stages = CHAINS[name][1]
    check_chain(name)
    done: list[tuple[Path, TrainConfig]] = []
    for stage in stages:
        cfg = replace(PRESETS[stage][1], out_dir=out_dir)
        run = train(cfg)
        print(f"stage {stage}: exported {export_run(run, cfg)}")
        done.append((run, cfg))
    folder = Path(out_dir) / name
    folder.mkdir(parents=True, exist_ok=True)
    policy = export_chain(name, done, folder / f"{name}.onnx")
    evaluate.main(
        [str(policy), "--episodes", str(episodes), "--workers", str(workers), "--out", str(folder), "--cards"]
    )
    return policy


def check_chain(name: str) -> None:
    """A chain is closed: every stage is a preset, the first starts from nothing and each
    other from the stage before it, so the chain remakes its policy from a clean tree."""
    stages = CHAINS[name][1]
    missing = [s for s in stages if s not in PRESETS]
    if missing:
        raise ValueError(f"chain {name!r}: stages {missing} are not presets (config.PRESETS)")
    starts = [PRESETS[s][1].init_from for s in stages]
    expected = ["", *stages[:-1]]
    if starts != expected:
        raise ValueError(f"chain {name!r}: its stages start from {starts}, expected {expected}")


def main(argv: list[str] | None = None) -> None:
    import sys

    import tyro

    args = sys.argv[1:] if argv is None else argv
    if args and args[0] in CHAINS:
        ap = argparse.ArgumentParser(prog=f"mimicgrasp-train {args[0]}", description=CHAINS[args[0]][0])
        ap.add_argument("--out-dir", default="runs", help="where every stage's run folder goes")
        ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes per cell")
        ap.add_argument("--workers", type=int, default=2, help="evaluation processes")
        opts = ap.parse_args(args[1:])
        print(f"exported {train_chain(args[0], opts.out_dir, opts.episodes, opts.workers)}")
        return
    cfg = tyro.extras.overridable_config_cli(PRESETS, prog="mimicgrasp-train", args=args)
    run = train(cfg)
    from .export import export_run

    onnx_path = export_run(run, cfg)
    print(f"exported {onnx_path}")


if __name__ == "__main__":
    main()
