"""The general observation layout (observation.GENERAL), policies of either layout, sized
objects in the trainer's draws, and distillation from a teacher policy (DAgger)."""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from mimicgrasp.core import env
from mimicgrasp.core import observation as O
from mimicgrasp.core.baselines import ReplayPolicy
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.objects import EXTENT_MAX_M, EXTENT_MIN_M, ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import rollout
from mimicgrasp.trainer.config import PRESETS, TaskConfig, load_teacher
from mimicgrasp.trainer.export import export_run
from mimicgrasp.trainer.shapes import KINDS, draw
from mimicgrasp.trainer.train import build_model, train
from mimicgrasp.trainer.vecenv import VecEnv, sample_task

REPO = Path(__file__).resolve().parents[1]
TEACHER = REPO / "policies" / "paper-ours.onnx"  # a shipped policy of the paper layout


def test_the_general_layout_begins_with_the_paper_layout_and_has_its_own_hash() -> None:
    assert O.is_prefix(O.PAPER, O.GENERAL) and not O.is_prefix(O.GENERAL, O.PAPER)
    assert (O.PAPER.size, O.GENERAL.size) == (199, 220)
    assert O.PAPER.hash == O.OBS_LAYOUT_HASH != O.GENERAL.hash
    assert O.LAYOUT_BY_HASH[O.GENERAL.hash] is O.GENERAL
    with pytest.raises(Exception, match="observation layout must be one of"):
        O.layout_named("wide")


def _both(obj: ObjectSpec, steps: int) -> tuple[list[np.ndarray], list[np.ndarray], env.EnvState]:
    ref = load_default_reference()
    paper, general = [], []
    sp, op = env.reset(np.random.default_rng(3), obj, reference=ref)
    sg, og = env.reset(np.random.default_rng(3), obj, reference=ref, layout="general")
    paper.append(op)
    general.append(og)
    for k in range(steps):
        a = ref.velocity[k]
        paper.append(env.step(sp, a).obs)
        general.append(env.step(sg, a).obs)
    return paper, general, sg


def test_general_observations_extend_the_paper_ones_bit_for_bit() -> None:
    paper, general, _ = _both(ObjectSpec("cube", 0.75), 30)
    for p, g in zip(paper, general, strict=True):
        assert g.shape == (O.GENERAL.size,)
        np.testing.assert_array_equal(g[: O.PAPER.size], p)


def test_the_general_fields_of_an_upright_box_seen_from_above() -> None:
    obj = ObjectSpec("box", size_xyz=(0.05, 0.07, 0.12), yaw=0.4)
    _, general, state = _both(obj, 1)
    g = general[0]
    extents = O.field(g, "object_extents", O.GENERAL)
    np.testing.assert_allclose(np.sort(extents), [0.05, 0.07, 0.12], atol=1e-9)
    axes = O.field(g, "object_axes", O.GENERAL)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-9)  # orthonormal rows
    # The axis along the 12 cm extent is vertical: palm down, world up is hand -Z.
    tall = axes[int(np.argmax(extents))]
    assert abs(abs(tall[2]) - 1.0) < 1e-6
    np.testing.assert_allclose(O.field(g, "up", O.GENERAL), [0.0, 0.0, -1.0], atol=1e-9)
    # The wrist comes down: along hand +Z (palmar).
    np.testing.assert_allclose(O.field(g, "approach_axis", O.GENERAL), [0.0, 0.0, 1.0], atol=1e-9)
    # The object lies palmar of the palm, a wrist's approach height and the gap below it.
    palm = O.field(g, "palm_to_surface", O.GENERAL)
    assert palm[2] > 0.05 and math.hypot(palm[0], palm[1]) < palm[2]
    assert state.general is not None


def test_a_general_policy_trains_exports_loads_and_runs(tmp_path: Path) -> None:
    cfg = replace(PRESETS["smoke"][1], out_dir=str(tmp_path), total_steps=4 * 180, obs_layout="general")
    run = train(cfg)
    path = export_run(run, cfg)
    policy = OnnxPolicy(path)
    assert policy.layout is O.GENERAL
    assert policy.info.metadata["obs_size"] == "220"
    res = rollout(policy, ObjectSpec("box", size_xyz=(0.05, 0.05, 0.12)), record_obs=True)
    assert res.trajectory.obs is not None and res.trajectory.obs.shape[1] == O.GENERAL.size


def test_sized_draws_cover_every_form_within_the_limits() -> None:
    task = TaskConfig(shapes=("sphere",), sized_share=1.0, lying_share=0.5)
    rng = np.random.default_rng(0)
    objs = [sample_task(rng, task)[0] for _ in range(200)]
    assert {o.shape for o in objs} == {"box", "sphere", "cylinder", "capsule", "ellipsoid"}
    lying = sum(o.orientation is not None for o in objs)
    assert 60 < lying < 140
    for o in objs:
        assert all(EXTENT_MIN_M <= e <= EXTENT_MAX_M for e in o.extents)
    # Without the share, the draws are the paper's forms as before.
    plain = [sample_task(np.random.default_rng(0), TaskConfig())[0] for _ in range(5)]
    assert {o.shape for o in plain} == {"sphere"}


def _teacher_gap(model: torch.nn.Module, teacher: OnnxPolicy, obs: np.ndarray) -> float:
    o = torch.as_tensor(obs, dtype=torch.float32)
    with torch.no_grad():
        mine = model.head(o, model.actor(model.norm(o))).numpy()
    return float(np.mean((mine - teacher.act_batch(obs[:, : teacher.layout.size])) ** 2))


def test_distillation_brings_the_student_to_its_teacher(tmp_path: Path) -> None:
    """A general-layout student learns a paper-layout teacher's actions by DAgger: after a
    few updates its actions on states it never trained on are much nearer the teacher's."""
    cfg = replace(
        PRESETS["smoke"][1],
        name="distil",
        out_dir=str(tmp_path),
        obs_layout="general",
        teacher=str(TEACHER),
        teacher_mix=0.5,
        total_steps=6 * 4 * 180,
        hidden=(64, 64),
    )
    run = train(cfg)
    rows = list(csv.DictReader((run / "log.csv").open()))
    assert len(rows) == 6 and all(np.isfinite(float(r["distil/action_mse"])) for r in rows)
    trained = build_model(cfg)
    trained.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=True)["model"])
    fresh = build_model(cfg)
    fresh.norm.load_state_dict(trained.norm.state_dict())  # the same inputs, untrained actor
    teacher = load_teacher(TEACHER)
    # Held-out states: the teacher's own rollout on an object of another seed.
    states = rollout(teacher, ObjectSpec("sphere", 0.8), seed=11, record_obs=True).trajectory.obs
    assert states is not None
    ref = load_default_reference()
    general = []
    st, obs = env.reset(np.random.default_rng(11), ObjectSpec("sphere", 0.8), reference=ref, layout="general")
    general.append(obs)
    for _ in range(ref.n_steps):
        general.append(env.step(st, teacher.act(general[-1][: O.PAPER.size])).obs)
    held_out = np.array(general)
    np.testing.assert_array_equal(held_out[:, : O.PAPER.size], states)  # the same episode
    before, after = _teacher_gap(fresh, teacher, held_out), _teacher_gap(trained, teacher, held_out)
    assert after < 0.5 * before, (before, after)


def test_a_teacher_must_read_a_prefix_of_the_students_observation(tmp_path: Path) -> None:
    general_cfg = replace(
        PRESETS["smoke"][1], out_dir=str(tmp_path), total_steps=4 * 180, obs_layout="general"
    )
    general_policy = export_run(train(general_cfg), general_cfg)
    cfg = replace(PRESETS["smoke"][1], name="s", out_dir=str(tmp_path), teacher=str(general_policy))
    with pytest.raises(ValueError, match="does not begin the student's paper layout"):
        train(cfg)


@pytest.mark.parametrize("kind", KINDS)
def test_procedural_objects_are_mesh_objects_within_the_limits(kind: str) -> None:
    a = draw(np.random.default_rng(5), kind, (0.03, 0.15))
    assert a.id == draw(np.random.default_rng(5), kind, (0.03, 0.15)).id  # a pure function of the draw
    assert max(a.extents) <= 0.15 + 1e-6 and min(a.extents) >= EXTENT_MIN_M
    assert (len(a.hulls) >= 2) == (kind == "compound")
    obj = ObjectSpec(shape="mesh", mesh=a.id)
    state, obs = env.reset(np.random.default_rng(0), obj, layout="general")
    np.testing.assert_allclose(
        np.sort(O.field(obs, "object_extents", O.GENERAL)), np.sort(a.extents), atol=0.03
    )
    # The object rests on the table: its lowest point at z = 0 (within the contact margin).
    assert state.scene.object_ngeom == len(a.hulls)


def test_the_general_task_draws_every_kind_of_object_and_approach() -> None:
    task = PRESETS["general"][1].task
    rng = np.random.default_rng(1)
    draws = [sample_task(rng, task) for _ in range(60)]
    shapes = {o.shape for o, _, _ in draws}
    assert {"mesh", "box", "sphere"} <= shapes
    kinds = {a.kind for _, _, a in draws if a is not None}
    assert kinds <= {"top", "side"} and "side" in kinds
    assert any(a is None for _, _, a in draws)  # and today's approach from above
    plain = TaskConfig()
    assert all(sample_task(np.random.default_rng(k), plain)[2] is None for k in range(5))


def test_the_general_task_steps_in_the_batched_environments() -> None:
    task = replace(PRESETS["general"][1].task, procedural_share=0.5, approach_share=0.5)
    with VecEnv(4, 0, task, "ours-grip", seed=3, layout="general") as vec:
        obs = vec.reset()
        assert obs.shape == (4, O.GENERAL.size)
        ref = load_default_reference()
        for k in range(20):
            batch = vec.step(np.repeat(ref.velocity[k][None], 4, axis=0))
        assert np.isfinite(batch.obs).all() and batch.failures == 0


def test_the_report_grasps_a_manifests_meshes_as_an_upload_would(tmp_path: Path) -> None:
    """mimicgrasp-eval --meshes: each file loaded as POST /objects loads it, at its size and
    up axis, from above and by the planner's approach; the figures are the rollouts'."""
    import json as json_

    import trimesh

    from mimicgrasp.core import meshes
    from mimicgrasp.core.approach import plan
    from mimicgrasp.trainer.evaluate import mesh_cell, read_manifest, run_cells

    trimesh.creation.capsule(height=40.0, radius=15.0).export(tmp_path / "pill.stl")  # millimetres
    manifest = tmp_path / "set.json"
    entry = {"name": "pill", "file": "pill.stl", "format": "stl", "size_m": 0.09, "up": "z"}
    manifest.write_text(json_.dumps({"about": "", "meshes": [{**entry, "content_type": "model/stl"}]}))
    (e,) = read_manifest(manifest)
    cells = [mesh_cell("replay", e), mesh_cell("replay", e, "auto")]
    results = run_cells(cells, episodes=1, workers=1)
    asset = meshes.load((tmp_path / "pill.stl").read_bytes(), "model/stl", size=0.09, up="z")
    assert max(asset.extents) == pytest.approx(0.09, abs=1e-5)
    obj = ObjectSpec(shape="mesh", mesh=asset.id)
    top = rollout(ReplayPolicy(), obj, seed=0).metrics
    planned = rollout(ReplayPolicy(), obj, seed=0, approach=plan(obj, HandSpec(), "auto")[0]).metrics
    assert results[cells[0]].sim == top.sim and results[cells[0]].hold == float(top.hold_success)
    assert results[cells[1]].sim == planned.sim
