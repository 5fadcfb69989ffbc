"""The compiled sense, observation and reward (core/_step.c) against the numpy definition."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from mimicgrasp.core import env
from mimicgrasp.core.baselines import CurlUntilContactPolicy
from mimicgrasp.core.errors import InvalidInputError, PolicyOutputError, SimulationFailed
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reward import TERM_NAMES
from mimicgrasp.core.rollout import rollout

from .conftest import starve_arena

REPO = Path(__file__).resolve().parents[1]
CELLS = [("sphere", 0.75, 1.0), ("cube", 0.5, 0.8), ("cylinder", 1.2, (0.7, 1.0, 1.3, 1.0, 0.9))]


def test_the_extension_is_built_and_used() -> None:
    # The one path the environment runs (setup.py builds it; the install fails without it).
    assert env.kernel_available()
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    assert state.kernel is not None


@pytest.mark.parametrize(("shape", "scale", "fingers"), CELLS)
def test_compiled_step_equals_the_numpy_definition(shape: str, scale: float, fingers: object) -> None:
    """Every value of every step, closing on the object and opening again: the same to
    1e-12 (the order of a few sums differs), contacts exactly."""
    state, obs = env.reset(np.random.default_rng(2), ObjectSpec(shape, scale), HandSpec.from_scale(fingers))
    s0 = env.sense(state.scene, state.data)
    assert np.allclose(obs, env.observe(state, s0, np.zeros((15, 3))), rtol=0, atol=1e-12)
    actions = np.random.default_rng(3).uniform(-1.0, 2.5, size=(state.reference.n_steps, N_DOFS))
    actions[120:] *= -1.0
    prev = s0.joint_pos
    touched = 0
    for a in actions:
        res = env.step(state, a, reward=False)
        s = env.sense(state.scene, state.data)
        joint_vel = (s.joint_pos - prev) / (env.SUBSTEPS * state.scene.model.opt.timestep)
        prev = res.sensed.joint_pos
        k = res.sensed
        for name in ("joint_pos", "tips", "tip_vec", "tip_distance"):
            assert np.allclose(getattr(k, name), getattr(s, name), rtol=0, atol=1e-12), name
        assert np.array_equal(k.touching, s.touching)
        assert k.centroid_distance == pytest.approx(s.centroid_distance, abs=1e-12)
        assert k.penetration == pytest.approx(s.penetration, abs=1e-12)
        assert np.allclose(res.obs, env.observe(state, s, joint_vel), rtol=0, atol=1e-12)
        touched += int(k.touching.any())
    assert touched > 20, "the test needs steps with fingertips on the object"


def test_a_step_result_is_not_overwritten_by_the_next_step() -> None:
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    first = env.step(state, np.full(N_DOFS, 2.0), reward=False)
    kept = (first.obs.copy(), first.sensed.joint_pos.copy(), first.sensed.tip_distance.copy())
    env.step(state, np.full(N_DOFS, -2.0), reward=False)
    assert np.array_equal(first.obs, kept[0])
    assert np.array_equal(first.sensed.joint_pos, kept[1])
    assert np.array_equal(first.sensed.tip_distance, kept[2])


def test_the_numpy_reference_gives_the_same_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    """The same episode, stepped and recorded by the compiled step (its record rows) and by
    numpy (EpisodeRecorder.add): every trajectory field, observation and reward term."""
    obj = ObjectSpec("cube", 0.75)
    compiled = rollout(CurlUntilContactPolicy(), obj, seed=4, record_obs=True)
    monkeypatch.setattr(env, "NUMPY_REFERENCE", True)
    state, _ = env.reset(np.random.default_rng(0), obj)
    assert state.kernel is None and not env.kernel_available()
    numpy_only = rollout(CurlUntilContactPolicy(), obj, seed=4, record_obs=True)
    a, b = compiled.trajectory, numpy_only.trajectory
    for name in (
        "time",
        "dof",
        "palm_pos",
        "object_pos",
        "object_quat",
        "centroid_distance",
        "penetration",
        "obs",
    ):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.shape[0] == compiled.reference.n_steps + 1, name
        assert np.allclose(x, y, rtol=0, atol=1e-9), name
    assert np.array_equal(a.touching, b.touching) and a.touching.any()
    assert list(a.terms) == list(b.terms) == list(TERM_NAMES)
    for name in TERM_NAMES:
        assert a.terms[name].shape == (compiled.reference.n_steps,), name
        assert np.allclose(a.terms[name], b.terms[name], rtol=0, atol=1e-9), name
    assert compiled.metrics.hold_success == numpy_only.metrics.hold_success
    assert compiled.metrics.sim == pytest.approx(numpy_only.metrics.sim, abs=1e-9)
    assert compiled.episode_return == pytest.approx(numpy_only.episode_return, abs=1e-9)


def test_a_record_of_another_shape_is_refused() -> None:
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    n1 = state.reference.n_steps + 1
    assert state.kernel is not None
    with pytest.raises(InvalidInputError, match="float64"):
        state.kernel.record(np.zeros((n1 - 1, env.RECORD_SIZE)))
    with pytest.raises(InvalidInputError, match="float64"):
        state.kernel.record(np.zeros((n1, env.RECORD_SIZE), dtype=np.float32))
    with pytest.raises(InvalidInputError, match="float64"):
        state.kernel.record(np.zeros((n1, env.RECORD_SIZE)), np.zeros((n1, 3)))


def test_a_bad_action_changes_nothing_in_the_compiled_step() -> None:
    from mimicgrasp.core.errors import InvalidInputError

    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    env.step(state, np.full(N_DOFS, 1.0))
    ctrl, qpos, t = state.data.ctrl.copy(), state.data.qpos.copy(), state.t
    bad = np.full(N_DOFS, 0.5)
    bad[19] = np.nan
    with pytest.raises(InvalidInputError, match="finite"):
        env.step(state, bad)
    assert state.t == t
    assert np.array_equal(state.data.ctrl, ctrl) and np.array_equal(state.data.qpos, qpos)


def test_replay_steps_the_physics_as_mujoco_mj_step_does() -> None:
    """The benchmark's physics floor in C: the same end state, bit for bit, as the same
    actions through mujoco.mj_step."""
    import mujoco

    obj = ObjectSpec("sphere", 0.75)
    actions = np.random.default_rng(5).uniform(-2.0, 3.0, size=(120, N_DOFS))
    compiled, _ = env.reset(np.random.default_rng(1), obj)
    assert compiled.kernel is not None
    compiled.kernel.replay(actions)
    ref, _ = env.reset(np.random.default_rng(1), obj)
    for t, a in enumerate(actions):
        ref.data.ctrl[ref.scene.finger_act] = a
        ref.data.ctrl[ref.scene.wrist_act] = ref.wrist[t + 1]
        mujoco.mj_step(ref.scene.model, ref.data, nstep=env.SUBSTEPS)
    assert np.array_equal(compiled.data.qpos, ref.data.qpos)
    assert np.array_equal(compiled.data.qvel, ref.data.qvel)
    from mimicgrasp.core.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="one episode"):
        compiled.kernel.replay(np.zeros((500, N_DOFS)))


def _reference_episode(obj: ObjectSpec) -> tuple[int, str]:
    """Step the reference's own velocities; the control step and message of the failure."""
    state, _ = env.reset(np.random.default_rng(0), obj)
    for t, v in enumerate(state.reference.velocity[: state.reference.n_steps]):
        try:
            env.step(state, v, reward=False)
        except SimulationFailed as exc:
            return t, str(exc)
    return -1, ""


@pytest.mark.parametrize("numpy_reference", [False, True])
def test_a_mujoco_fatal_error_is_a_domain_error_and_the_process_goes_on(
    monkeypatch: pytest.MonkeyPatch, numpy_reference: bool
) -> None:
    """MuJoCo's default handler exits the process on mju_error: from the compiled step it
    would have killed a server worker. Both paths raise SimulationFailed at the same step."""
    if numpy_reference:
        monkeypatch.setattr(env, "NUMPY_REFERENCE", True)
    obj = ObjectSpec("sphere", 0.75)
    with monkeypatch.context() as m:
        starve_arena(m, obj)
        t, message = _reference_episode(obj)
    assert 10 < t < 170, message
    assert f"control step {t + 1}" in message and "mj_stackAlloc" in message
    # The same process keeps stepping ordinary scenes, on the compiled path when it is on.
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    assert (state.kernel is None) == numpy_reference
    for _ in range(30):
        env.step(state, np.full(N_DOFS, 1.0), reward=False)


def test_the_fatal_error_guard_is_per_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """A failing episode on one thread leaves an episode stepping at the same time on
    another thread untouched: bit for bit the episode it is alone."""
    obj = ObjectSpec("cube", 0.6)

    def clean() -> np.ndarray:
        state, _ = env.reset(np.random.default_rng(4), obj)
        return np.array([env.step(state, np.full(N_DOFS, 1.5), reward=False).obs for _ in range(150)])

    alone = clean()
    small_obj = ObjectSpec("sphere", 0.75)
    starve_arena(monkeypatch, small_obj)
    with ThreadPoolExecutor(2) as pool:
        failing = [pool.submit(_reference_episode, small_obj) for _ in range(3)]
        beside = pool.submit(clean)
        outcomes = [f.result() for f in failing]
    assert all(t > 10 and "mj_stackAlloc" in msg for t, msg in outcomes)
    assert np.array_equal(beside.result(), alone)


def _general_cases() -> list[tuple[ObjectSpec, HandSpec, str, bool]]:
    """(object, hand, reward setting, from the side): one geom and a compound's hulls, the
    eq. 5 ramp and constant weights, approaches from above and from the side."""
    from mimicgrasp.core.objects import MESH
    from mimicgrasp.trainer.shapes import draw

    asset = draw(np.random.default_rng(7), "compound", (0.06, 0.12))
    return [
        (ObjectSpec("box", size_xyz=(0.05, 0.07, 0.12), yaw=0.4), HandSpec(), "ours-grip", False),
        (ObjectSpec(shape=MESH, mesh=asset.id, yaw=0.3), HandSpec.from_scale(1.2), "ours", True),
        (ObjectSpec("sphere", 0.4), HandSpec.from_scale((0.8, 1.0, 1.3, 1.0, 0.9)), "pinch", False),
    ]


@pytest.mark.parametrize("case", range(3))
def test_compiled_general_fields_and_reward_equal_the_numpy_definition(
    monkeypatch: pytest.MonkeyPatch, case: int
) -> None:
    """The general layout's fields and every reward term, step by step, compiled against
    the numpy path (the same physics, stepped in lockstep): the same to 1e-12."""
    from mimicgrasp.core.approach import plan

    obj, hand, setting, side = _general_cases()[case]
    approach = plan(obj, hand, "side")[0] if side else None
    ref_rng, rng = np.random.default_rng(5), np.random.default_rng(5)
    compiled, obs_c = env.reset(rng, obj, hand, setting=setting, approach=approach, layout="general")
    with monkeypatch.context() as m:
        m.setattr(env, "NUMPY_REFERENCE", True)
        numpy_state, obs_n = env.reset(
            ref_rng, obj, hand, setting=setting, approach=approach, layout="general"
        )
    assert compiled.kernel is not None and numpy_state.kernel is None
    assert obs_c.shape == obs_n.shape == (220,)
    np.testing.assert_allclose(obs_c, obs_n, rtol=0, atol=1e-12)
    policy = OnnxPolicy(REPO / "policies" / "default.onnx")  # a grasp that touches and lifts
    touched = drifted = 0
    while not compiled.done:
        a = policy.act(obs_c)
        rc, rn = env.step(compiled, a), env.step(numpy_state, a)
        obs_c = rc.obs
        np.testing.assert_array_equal(compiled.data.qpos, numpy_state.data.qpos)
        np.testing.assert_allclose(rc.obs, rn.obs, rtol=0, atol=1e-12)
        assert list(rc.terms) == list(rn.terms)
        for name, value in rn.terms.items():
            assert rc.terms[name] == pytest.approx(value, abs=1e-12), name
        assert rc.reward == pytest.approx(rn.reward, abs=1e-12)
        touched += int(rc.sensed.touching.any())
        drifted += int(rc.terms["r_h"] < 0.0)
    assert touched > 20 and drifted > 10, "the test needs steps in contact and after the lift"


@pytest.mark.parametrize("numpy_reference", [False, True])
@pytest.mark.parametrize("bad", [np.full(N_DOFS, np.nan), np.zeros(3), np.zeros((1, N_DOFS))])
def test_a_bad_policy_output_is_a_policy_error_on_both_paths(
    monkeypatch: pytest.MonkeyPatch, numpy_reference: bool, bad: np.ndarray
) -> None:
    """The step checks the action (the rollout does not check it twice): a policy's
    non-finite or misshapen output is a PolicyOutputError naming the step, not a client's
    InvalidInputError."""
    monkeypatch.setattr(env, "NUMPY_REFERENCE", numpy_reference)

    class Bad:
        def reset(self) -> None:
            return None

        def act(self, obs: np.ndarray) -> np.ndarray:
            return bad

    with pytest.raises(PolicyOutputError, match="misshapen actions at control step 1: expected 20"):
        rollout(Bad(), ObjectSpec())


def test_a_batch_of_steps_is_each_episodes_own_step() -> None:
    """env.step_batch (the trainer's shards, one call for many episodes) steps each episode
    exactly as env.step does: the observation, the terms and the record, bit for bit; an
    episode that diverges is coded 2 and the others step on."""
    from mimicgrasp.core.errors import SimulationDiverged
    from mimicgrasp.core.rollout import EpisodeRecorder

    cells = [ObjectSpec("sphere", 0.75), ObjectSpec("cube", 0.5), ObjectSpec("cylinder", 1.2, yaw=0.3)]
    hands = [HandSpec(), HandSpec.from_scale(0.8), HandSpec.from_scale((1.2, 0.9, 1.0, 0.8, 1.1))]

    def episodes() -> tuple[list[env.EnvState], list[EpisodeRecorder]]:
        states, recs = [], []
        for k, (obj, hand) in enumerate(zip(cells, hands, strict=True)):
            state, obs = env.reset(np.random.default_rng(k), obj, hand)
            rec = EpisodeRecorder(state.reference.n_steps)
            rec.begin(state, obs)
            states.append(state)
            recs.append(rec)
        return states, recs

    batch, batch_recs = episodes()
    alone, alone_recs = episodes()
    rng = np.random.default_rng(7)
    obs = np.empty((3, batch[0].layout.size), dtype=np.float32)
    terms = np.empty((3, len(TERM_NAMES)), dtype=np.float32)
    live = [0, 1, 2]
    for t in range(30):
        actions = rng.normal(0.0, 2.0, size=(3, N_DOFS))
        if t == 20:  # blow one episode up, in both copies
            batch[1].data.qvel[:] = alone[1].data.qvel[:] = 1e9
        codes = env.step_batch([batch[i] for i in live], actions[live], obs[: len(live)], terms[: len(live)])
        for k, i in enumerate(live):
            if t == 20 and i == 1:
                assert codes[k] == 2 and batch[i].t == 20
                with pytest.raises(SimulationDiverged):
                    env.step(alone[i], actions[i])
                continue
            assert codes[k] == 0
            res = env.step(alone[i], actions[i])
            batch_recs[i].caught_up(batch[i], True)
            alone_recs[i].add_step(alone[i], res)
            assert batch[i].t == alone[i].t == t + 1
            assert np.array_equal(obs[k], res.obs.astype(np.float32))
            assert np.array_equal(terms[k], np.array([res.terms[n] for n in TERM_NAMES], dtype=np.float32))
        if t == 20:
            live = [0, 2]  # the trainer resets a diverged episode
    for i in (0, 2):
        assert np.array_equal(batch_recs[i].rows, alone_recs[i].rows)
    with pytest.raises(InvalidInputError, match=r"finite velocities"):
        env.step_batch(batch[:1], np.full((1, N_DOFS), np.nan), obs[:1], terms[:1])
    with pytest.raises(InvalidInputError, match=r"\[2, 20\] actions"):
        env.step_batch(batch[:2], np.zeros((3, N_DOFS)), obs[:2], terms[:2])
    with pytest.raises(InvalidInputError, match="float32"):
        env.step_batch(batch[:1], np.zeros((1, N_DOFS)), obs[:1].astype(np.float64), terms[:1])


def test_the_reference_fingertips_are_mujocos_kinematics_frame_by_frame() -> None:
    import mujoco

    from mimicgrasp.core.hand import to_hand_frame
    from mimicgrasp.core.reference import load_default_reference
    from mimicgrasp.core.scene import build_scene

    ref = load_default_reference()
    scene = build_scene(HandSpec.from_scale((1.2, 0.9, 1.0, 0.8, 1.1)), ObjectSpec("cube", 0.8))
    got = env.reference_tips(scene, ref)
    d = mujoco.MjData(scene.model)
    for k in (0, 60, 120, ref.n_steps):
        d.qpos[scene.dof_qpos] = ref.dof[k]
        mujoco.mj_kinematics(scene.model, d)
        want = to_hand_frame(d, scene.palm_body, d.geom_xpos[scene.tip_geom])
        assert np.allclose(got[k], want, rtol=0, atol=1e-12), k
    assert got.shape == (ref.n_steps + 1, 5, 3) and np.ptp(got[:, 1, 2]) > 0.01  # the tips move
