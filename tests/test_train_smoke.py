"""CI smoke: a few thousand steps of PPO, export, parity, evaluation of a couple of cells."""

from __future__ import annotations

import copy
import csv
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from mimicgrasp.core import env
from mimicgrasp.core.baselines import ReplayPolicy
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.observation import OBS_SIZE
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import rollout
from mimicgrasp.trainer import evaluate
from mimicgrasp.trainer.config import PRESETS, preset_of
from mimicgrasp.trainer.evaluate import Cell, run_cells
from mimicgrasp.trainer.export import export_run
from mimicgrasp.trainer.train import train
from mimicgrasp.trainer.version import code_version


def test_smoke_train_export_evaluate(tmp_path: Path) -> None:
    cfg = replace(PRESETS["smoke"][1], out_dir=str(tmp_path), total_steps=2 * 4 * 180)
    run = train(cfg)
    rows = list(csv.DictReader((run / "log.csv").open()))
    assert [int(r["update"]) for r in rows] == [1, 2]
    assert all(np.isfinite(float(r["loss/value"])) for r in rows)
    # Every term the reward returns on a real step is a column of the log, none left out.
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec("sphere", 0.75))
    returned = env.step(state, np.zeros(N_DOFS)).terms
    assert {f"reward/{k}" for k in returned} <= set(rows[0]), set(returned) - {
        c.removeprefix("reward/") for c in rows[0]
    }
    summary = json.loads((run / "summary.json").read_text())
    assert summary["code_version"] == code_version()  # recorded when the run started
    # The card names the code the run was trained with, not the code at export time.
    (run / "summary.json").write_text(json.dumps({**summary, "code_version": "0.1.0+trained"}))
    path = export_run(run, cfg)  # raises if parity fails
    policy = OnnxPolicy(path)
    assert policy.info.metadata["training_steps"] == str(2 * 4 * 180)
    assert policy.info.metadata["code_version"] == "0.1.0+trained"
    assert policy.act(np.zeros(OBS_SIZE)).shape == (20,)
    results = run_cells(
        [Cell(str(path), "sphere", 0.75), Cell(str(path), "cube", 0.5)], episodes=1, workers=1
    )
    for cell, r in results.items():  # a cell's figures are its episodes' (seed 0 here)
        m = rollout(OnnxPolicy(path), ObjectSpec(cell.shape, cell.scale), seed=0).metrics
        assert (r.sim, r.eta, r.hold, r.pen_mm) == (m.sim, m.eta, float(m.hold_success), m.max_penetration_mm)


def test_resume_continues_the_log(tmp_path: Path) -> None:
    cfg = replace(PRESETS["smoke"][1], out_dir=str(tmp_path), total_steps=4 * 180)
    run = train(cfg)
    cfg2 = replace(cfg, total_steps=2 * 4 * 180, resume=str(run / "checkpoint.pt"))
    train(cfg2)
    rows = list(csv.DictReader((run / "log.csv").open()))
    assert [int(r["update"]) for r in rows] == [1, 2]
    assert float(rows[1]["wall_s"]) >= float(rows[0]["wall_s"])


def test_same_seed_same_training(tmp_path: Path) -> None:
    logs = []
    for k in range(2):
        cfg = replace(PRESETS["smoke"][1], out_dir=str(tmp_path / str(k)), total_steps=4 * 180)
        run = train(cfg)
        logs.append(next(csv.DictReader((run / "log.csv").open())))
    for key in ("episode/return", "loss/policy", "loss/value", "reward/total"):
        assert logs[0][key] == logs[1][key], key


def test_against_compares_candidates_on_the_target_cells(capsys: object) -> None:
    """mimicgrasp-eval POLICY --against OTHER: one row a policy, one column a target group
    (mean Sim, hold success, worst penetration), the numbers those cells give (here the two
    baselines, one episode a cell)."""
    import pytest

    from mimicgrasp.trainer.evaluate import TARGET_GROUPS, main

    main(["replay", "--against", "curl", "--episodes", "1", "--workers", "2"])
    out = capsys.readouterr().out.strip().splitlines()  # type: ignore[attr-defined]
    assert len(out) == 4 and out[0].count("Sim / hold") == len(TARGET_GROUPS)
    rows = {line.split("|")[1].strip(): line for line in out[2:]}
    assert set(rows) == {"`replay`", "`curl`"}
    # Replay ignores the object: Sim 100% on every cell's reference, holds little.
    replay = rows["`replay`"].split("|")[2].strip()
    sim, _hold, pen = (float(v.strip().removesuffix("mm").strip().rstrip("%")) for v in replay.split("/"))
    assert sim == pytest.approx(100.0, abs=20.0) and pen < 20.0
    curl = rows["`curl`"].split("|")[2].strip()
    assert float(curl.split("/")[0].strip().rstrip("%")) < sim  # curl ignores the reference
    with pytest.raises(Exception, match="cannot load"):
        main(["replay", "--against", "/nonexistent.onnx"])


def test_a_run_is_known_by_its_preset() -> None:
    """The model card names the preset a run was; the run's name and where it logged do not
    count, anything it learned with does."""

    def as_json(cfg: object) -> dict[str, object]:
        return json.loads(json.dumps(asdict(cfg)))  # type: ignore[call-overload]

    cfg = replace(PRESETS["ours-wrap"][1], name="a-run", progress=False, out_dir="elsewhere")
    assert preset_of(as_json(cfg)) == "ours-wrap"
    assert preset_of(as_json(replace(cfg, seed=2))) is None
    assert preset_of(as_json(replace(cfg, ppo=replace(cfg.ppo, learning_rate=5e-5)))) is None
    # A run older than a field (here the task's uniform_hand_share and per-size settings)
    # had its default.
    older = as_json(cfg)
    for key in ("uniform_hand_share", "pinch_setting", "large_setting", "large_from"):
        del older["task"][key]  # type: ignore[attr-defined]
    assert preset_of(older) == "ours-wrap"
    sizes_all = as_json(replace(PRESETS["sizes-all"][1], name="another-run"))
    assert preset_of(sizes_all) == "sizes-all"
    assert preset_of({**sizes_all, "task": {**sizes_all["task"], "pinch_setting": ""}}) is None  # type: ignore[dict-item]
    assert preset_of({**as_json(cfg), "no_such_field": 1}) is None


def test_the_reports_other_hands_are_real_hands() -> None:
    """Every hand the report adds to the paper's is a valid HandSpec of the scales its name
    gives, and a cell runs on it."""
    from mimicgrasp.core.hand import HandSpec
    from mimicgrasp.trainer.evaluate import OTHER_HANDS, hand_of, run_cell

    for name, scale in OTHER_HANDS.items():
        assert hand_of(name) == HandSpec.from_scale(scale) != HandSpec()
    assert hand_of("short") == HandSpec.from_scale(0.7)
    name = "per-finger B (1.25, 0.9, 1.1, 0.8, 1.0)"
    result = run_cell((Cell("replay", "sphere", 0.75, name), 1))
    m = rollout(
        ReplayPolicy(), ObjectSpec("sphere", 0.75), HandSpec.from_scale(OTHER_HANDS[name]), seed=0
    ).metrics
    assert (result.sim, result.pen_mm) == (m.sim, m.max_penetration_mm)


def _log(path: Path, returns: list[float], holds: list[float]) -> None:
    path.mkdir(parents=True)
    with (path / "log.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "episode/return", "episode/hold_success"])
        for i, (r, h) in enumerate(zip(returns, holds, strict=True)):
            w.writerow([(i + 1) * 1000, r, h])


def test_convergence_reads_every_seed_of_a_setting(tmp_path: Path) -> None:
    """Fig. 6 in numbers over seeds: the 5-update moving averages cross 90% of the gain and
    hold 0.8 where the synthetic logs put them, a run that never holds is named, and a
    setting's reruns (name-s1, ...) are found beside it."""
    ramp = [0.0] * 10 + [float(i) for i in range(1, 11)] + [10.0] * 20
    _log(tmp_path / "paper-ours", ramp, [0.0] * 15 + [1.0] * 25)
    seed = 1
    rerun = f"paper-ours-s{seed}"  # seed_runs finds a preset's reruns as <name>-s<seed>
    _log(tmp_path / rerun, ramp[5:] + [10.0] * 5, [0.0] * 10 + [1.0] * 30)
    _log(tmp_path / "paper-deepmimic", ramp, [0.5] * 40)
    c = evaluate.run_convergence(list(csv.DictReader((tmp_path / "paper-ours" / "log.csv").open())))
    # Average j covers rows j..j+4 and is logged at row j + 4 ((j + 5) * 1000 steps). 90% of
    # the 0 -> 10 gain is first reached at j = 17 (8, 9, 10, 10, 10: 9.4).
    assert c.first_return == 0.0 and c.final_return == 10.0
    assert c.steps_to_gain == 22_000
    # Hold >= 0.8 needs four of five ones: rows 15.. are ones, so j = 14.
    assert c.steps_to_hold == 19_000
    assert [p.parent.name for p in evaluate.seed_runs(tmp_path, "paper-ours")] == [
        "paper-ours",
        rerun,
    ]
    rows = {line.split(" | ")[0].strip("| "): line for line in evaluate.convergence(tmp_path)[2:]}
    assert set(rows) == {"ours", "deepmimic"}
    # The rerun is 5 updates ahead: 17k to the gain, 14k to the hold.
    assert "| 2 |" in rows["ours"] and "(22k, 17k)" in rows["ours"] and "(19k, 14k)" in rows["ours"]
    assert "| 1 |" in rows["deepmimic"] and rows["deepmimic"].endswith("| 22k | never |")


def test_a_chain_trains_its_stages_exports_one_network_and_evaluates_it(tmp_path: Path) -> None:
    """`mimicgrasp-train smoke-chain`: both stages (a distillation, then PPO from it), one
    exported network that names every stage, its evaluation and its card."""
    from mimicgrasp.trainer.config import CHAINS
    from mimicgrasp.trainer.train import main

    main(["smoke-chain", "--out-dir", str(tmp_path), "--episodes", "1", "--workers", "1"])
    folder = tmp_path / "smoke-chain"
    policy = OnnxPolicy(folder / "smoke-chain.onnx")
    stages = json.loads(policy.info.metadata["stages"])
    assert [s["preset"] for s in stages] == list(CHAINS["smoke-chain"][1])
    assert sum(s["steps"] for s in stages) == int(policy.info.metadata["training_steps"])
    assert policy.layout.name == PRESETS["smoke-general"][1].obs_layout
    distil_log = list(csv.DictReader((tmp_path / "smoke-distil" / "log.csv").open()))
    assert all(np.isfinite(float(r["distil/action_mse"])) for r in distil_log)
    assert "distil/action_mse" not in next(csv.DictReader((tmp_path / "smoke-general" / "log.csv").open()))
    report = (folder / "EVAL.md").read_text()
    assert "## Sized objects" in report and (folder / "sizes.png").exists()
    card = (folder / "smoke-chain.md").read_text()
    assert "one network, trained by `mimicgrasp-train smoke-chain` in 2 stages" in card
    assert "preset `smoke-distil`" in card and "preset `smoke-general`" in card


def test_critic_warmup_freezes_the_actor_and_fixed_std_holds(tmp_path: Path) -> None:
    """critic_warmup: the first updates move the critic alone; ppo.fixed_std: the action
    noise stays at its value, whatever the loss says."""
    import math

    import torch

    from mimicgrasp.trainer.train import build_model, seed_everything

    cfg = replace(
        PRESETS["smoke"][1],
        out_dir=str(tmp_path),
        total_steps=4 * 180,
        critic_warmup=1,
        ppo=replace(PRESETS["smoke"][1].ppo, fixed_std=0.05),
    )
    seed_everything(cfg.seed)
    before = build_model(cfg).state_dict()  # train() builds the same network from the seed
    run = train(cfg)
    after = torch.load(run / "checkpoint.pt", weights_only=True)["model"]
    actor = [k for k in before if k.startswith("actor.")]
    critic = [k for k in before if k.startswith("critic.")]
    assert actor and critic
    assert all(torch.equal(before[k], after[k]) for k in actor)
    assert not all(torch.equal(before[k], after[k]) for k in critic)
    assert torch.allclose(after["log_std"], torch.full_like(after["log_std"], math.log(0.05)))
    # Past the warm-up the actor learns.
    run2 = train(replace(cfg, name="learns", critic_warmup=0))
    moved = torch.load(run2 / "checkpoint.pt", weights_only=True)["model"]
    assert not all(torch.equal(before[k], moved[k]) for k in actor)


def test_self_imitation_keeps_the_steps_of_whole_successful_episodes() -> None:
    """successful_rows: every step of an environment whose episode spans the update and
    held within the penetration bound; none of a failed, dropped or restarted one."""
    import torch

    from mimicgrasp.core.rollout import CLEAN_PENETRATION_MM
    from mimicgrasp.trainer.train import Rollout, successful_rows

    T, N = 6, 4
    buf = Rollout(T, N, 3, N_DOFS)
    buf.done[-1] = 1.0
    buf.done[2, 3] = 1.0  # env 3 failed mid-update and restarted: its episode is not whole
    episodes = [
        {"env": 0.0, "hold_success": 1.0, "max_penetration_mm": 1.0},
        {"env": 1.0, "hold_success": 0.0, "max_penetration_mm": 1.0},  # dropped
        {"env": 2.0, "hold_success": 1.0, "max_penetration_mm": CLEAN_PENETRATION_MM + 0.5},
        {"env": 3.0, "hold_success": 1.0, "max_penetration_mm": 1.0},
    ]
    rows = successful_rows(buf, episodes)
    assert rows.shape == (T, N)
    assert torch.equal(rows[:, 0], torch.ones(T, dtype=torch.bool))
    assert not rows[:, 1:].any()


def test_a_self_imitation_stage_runs_and_logs(tmp_path: Path) -> None:
    cfg = replace(
        PRESETS["smoke"][1],
        out_dir=str(tmp_path),
        total_steps=2 * 4 * 180,
        self_imitation=True,
        ppo=replace(PRESETS["smoke"][1].ppo, fixed_std=0.05),
    )
    run = train(cfg)
    rows = list(csv.DictReader((run / "log.csv").open()))
    assert len(rows) == 2 and all(abs(float(r["policy/std"]) - 0.05) < 1e-6 for r in rows)
    assert all(float(r["distil/memory"]) >= 0 for r in rows)


def test_self_imitation_beside_a_teacher_regresses_both_labels() -> None:
    """With ``own`` rows, a distillation update's memory holds every state with the
    teacher's label and the successful states again with the student's own actions."""
    import torch

    from mimicgrasp.trainer.train import Rollout, build_model, imitate

    cfg = replace(PRESETS["smoke"][1], teacher_buffer=4)
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    T, N = 8, 4
    buf = Rollout(T, N, model.layout.size, N_DOFS)
    buf.obs.normal_()
    buf.taken.fill_(0.5)  # the actions the student executed
    buf.target.fill_(-0.5)  # the teacher's labels
    buf.done[-1] = 1.0
    own = torch.zeros(T, N, dtype=torch.bool)
    own[:, 1] = True
    memory: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    stats = imitate(model, opt, buf, memory, cfg, own=own)
    obs, target, _ = memory[0]
    assert obs.shape[0] == T * N + T and stats["distil/memory"] == T * N + T
    assert int((target == -0.5).all(1).sum()) == T * N and int((target == 0.5).all(1).sum()) == T


def test_an_imitation_without_its_critic_teaches_the_actor_the_same() -> None:
    """imitation_critic off: the actor's weights after a distillation update are the same,
    bit for bit, as with the critic fitted beside it, and the critic does not move."""
    import torch

    from mimicgrasp.trainer.train import Rollout, build_model, imitate

    cfg = replace(PRESETS["smoke"][1], teacher_buffer=4)
    T, N = 8, 4
    torch.manual_seed(3)
    model = build_model(cfg)
    buf = Rollout(T, N, model.layout.size, N_DOFS)
    buf.obs.normal_()
    buf.target.normal_()
    buf.reward.normal_()
    buf.done[-1] = 1.0
    after = {}
    for with_critic in (True, False):
        twin = copy.deepcopy(model)
        opt = torch.optim.Adam(twin.parameters(), lr=1e-3)
        torch.manual_seed(7)  # the same minibatches
        stats = imitate(twin, opt, buf, [], replace(cfg, imitation_critic=with_critic))
        assert ("loss/value" in stats) == with_critic
        after[with_critic] = twin
    fitted, unfitted = after[True], after[False]
    actors = zip(
        fitted.actor.parameters(), unfitted.actor.parameters(), model.actor.parameters(), strict=True
    )
    for a, b, start in actors:
        assert torch.equal(a, b) and not torch.equal(a, start)
    critics = zip(
        fitted.critic.parameters(), unfitted.critic.parameters(), model.critic.parameters(), strict=True
    )
    for moved, kept, start in critics:
        assert torch.equal(kept, start) and not torch.equal(moved, start)


def test_own_on_meshes_labels_mesh_episodes_by_their_own_held_actions() -> None:
    """own_on_meshes: the teacher labels every state but a mesh episode's; a mesh episode
    that held joins with the actions executed, one that dropped not at all."""
    import torch

    from mimicgrasp.trainer.train import Rollout, _labels, mesh_rows

    T, N = 6, 4
    buf = Rollout(T, N, 3, N_DOFS)
    buf.done[-1] = 1.0
    episodes = [
        {"env": 0.0, "hold_success": 1.0, "max_penetration_mm": 1.0, "mesh": 1.0},  # held
        {"env": 1.0, "hold_success": 0.0, "max_penetration_mm": 1.0, "mesh": 1.0},  # dropped
        {"env": 2.0, "hold_success": 1.0, "max_penetration_mm": 1.0, "mesh": 0.0},
        {"env": 3.0, "hold_success": 0.0, "max_penetration_mm": 1.0, "mesh": 0.0},
    ]
    assert torch.equal(mesh_rows(buf, episodes)[0], torch.tensor([True, True, False, False]))
    cfg = replace(PRESETS["smoke-distil"][1], own_on_meshes=True)
    rows, own = _labels(cfg, buf, episodes)
    assert rows is not None and own is not None
    assert torch.equal(rows[0], torch.tensor([False, False, True, True])) and rows.shape == (T, N)
    assert torch.equal(own[0], torch.tensor([True, False, False, False]))
    both = replace(cfg, self_imitation=True)  # every held episode's own actions
    _, own = _labels(both, buf, episodes)
    assert own is not None and torch.equal(own[0], torch.tensor([True, False, True, False]))
    assert _labels(replace(cfg, own_on_meshes=False), buf, episodes) == (None, None)


def test_a_distillation_keeps_the_actions_executed(tmp_path: Path) -> None:
    """collect: ``taken`` is the teacher's action where it acted (teacher_mix 1) and the
    student's sample where it did not (0); the episodes say which were on a mesh."""
    import torch

    from mimicgrasp.trainer.train import Rollout, Teacher, build_model, collect
    from mimicgrasp.trainer.vecenv import VecEnv

    cfg = PRESETS["smoke-distil"][1]
    task = replace(cfg.task, procedural_share=0.5)
    model = build_model(cfg)
    T = load_default_reference().n_steps
    for mix in (1.0, 0.0):
        teacher = Teacher.of(replace(cfg, teacher_mix=mix))
        assert teacher is not None
        with VecEnv(2, 0, task, cfg.setting, seed=1, layout=cfg.obs_layout) as vec:
            buf = Rollout(T, 2, model.layout.size, N_DOFS)
            _, episodes, _ = collect(vec, model, vec.reset(), buf, 0.1, teacher)
        assert torch.equal(buf.taken, buf.target if mix else buf.u)
        assert not torch.equal(buf.u, buf.target)
        assert len(episodes) == 2 and all(e["mesh"] in (0.0, 1.0) for e in episodes)
        assert all(0.6 <= e["hand_min"] <= e["hand_max"] <= 1.5 for e in episodes)


def test_an_own_on_meshes_stage_runs_and_logs_its_meshes(tmp_path: Path) -> None:
    cfg = replace(
        PRESETS["smoke-distil"][1],
        out_dir=str(tmp_path),
        own_on_meshes=True,
        task=replace(PRESETS["smoke-distil"][1].task, procedural_share=1.0),
    )
    run = train(cfg)
    rows = list(csv.DictReader((run / "log.csv").open()))
    assert len(rows) == 2
    # Every episode was on a mesh: the mesh hold rate is the hold rate.
    assert all(r["episode/mesh_hold_success"] == r["episode/hold_success"] for r in rows)


def test_own_beyond_scales_labels_hands_the_teacher_never_had_as_meshes() -> None:
    """own_beyond_scales: an episode whose hand has a segment scale outside the range is
    labelled as a mesh episode; one inside it keeps the teacher's labels."""
    import torch

    from mimicgrasp.trainer.train import Rollout, _labels

    T, N = 4, 3
    buf = Rollout(T, N, 3, N_DOFS)
    buf.done[-1] = 1.0
    plain = {"hold_success": 1.0, "max_penetration_mm": 1.0, "mesh": 0.0}
    episodes = [
        {**plain, "env": 0.0, "hand_min": 0.8, "hand_max": 1.2},
        {**plain, "env": 1.0, "hand_min": 0.8, "hand_max": 1.45},  # a long segment
        {**plain, "env": 2.0, "hand_min": 0.62, "hand_max": 1.0},  # a short one
    ]
    cfg = replace(PRESETS["smoke-distil"][1], own_on_meshes=True, own_beyond_scales=(0.7, 1.3))
    rows, own = _labels(cfg, buf, episodes)
    assert rows is not None and own is not None
    assert torch.equal(rows[0], torch.tensor([True, False, False]))
    assert torch.equal(own[0], torch.tensor([False, True, True]))
    rows, own = _labels(replace(cfg, own_beyond_scales=(0.0, 0.0)), buf, episodes)
    assert rows is not None and own is not None and bool(rows.all()) and not own.any()
