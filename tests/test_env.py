"""Environment invariants over the whole grid: start, determinism, reward, observation."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from mimicgrasp.core import env, observation
from mimicgrasp.core.errors import InvalidInputError, SimulationDiverged
from mimicgrasp.core.hand import MAX_DOF_SPEED
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.reward import SETTINGS, TERM_RANGES, WEIGHTS, RewardSetting

from .conftest import baseline_rollout, hand_of


def test_observation_has_the_papers_199_values() -> None:
    assert observation.OBS_SIZE == 199
    starts = [observation.SLICES[f.name].start for f in observation.FIELDS]
    assert starts == sorted(starts) and starts[0] == 0


def test_no_initial_penetration(cell: tuple[str, float, str]) -> None:
    shape, scale, hand = cell
    state, obs = env.reset(np.random.default_rng(0), ObjectSpec(shape, scale), hand_of(hand))
    d = state.data
    assert obs.shape == (observation.OBS_SIZE,)
    assert np.all(np.isfinite(obs))
    # The object rests on the table (touching it, not sunk) and nothing touches the hand.
    for i in range(d.ncon):
        c = d.contact[i]
        pair = {c.geom1, c.geom2}
        assert pair == {state.scene.object_geom, state.scene.table_geom}, "hand in contact at start"
        assert c.dist > -1e-4
    # A tenth of a second with the hand still far above: the object stays where it was put.
    before = d.xpos[state.scene.object_body].copy()
    mujoco.mj_step(state.scene.model, d, nstep=50)
    assert np.linalg.norm(d.xpos[state.scene.object_body] - before) < 1e-3


def test_same_seed_same_trajectory_bit_for_bit(cell: tuple[str, float, str]) -> None:
    shape, scale, hand = cell
    a = baseline_rollout("curl", shape, scale, hand, seed=3)
    baseline_rollout.cache_clear()  # force a genuinely new rollout
    b = baseline_rollout("curl", shape, scale, hand, seed=3)
    assert a is not b
    assert np.array_equal(a.trajectory.dof, b.trajectory.dof)
    assert np.array_equal(a.trajectory.object_pos, b.trajectory.object_pos)
    assert np.array_equal(a.trajectory.terms["total"], b.trajectory.terms["total"])


def test_different_seeds_differ() -> None:
    a = baseline_rollout("replay", "sphere", 0.75, "normal", seed=1)
    b = baseline_rollout("replay", "sphere", 0.75, "normal", seed=2)
    assert not np.array_equal(a.trajectory.dof, b.trajectory.dof)


def _check_terms(terms: dict[str, np.ndarray], setting: RewardSetting) -> None:
    for name, values in terms.items():
        lo, hi = TERM_RANGES[name]
        assert np.all(np.isfinite(values)), name
        assert np.all(values >= lo - 1e-12) and np.all(values <= hi + 1e-12), name
    imitation = WEIGHTS.w_p * terms["r_p"] + WEIGHTS.w_v * terms["r_v"] + WEIGHTS.w_e * terms["r_e"]
    adaptive = WEIGHTS.w_rho * terms["r_rho"] + WEIGHTS.w_c * terms["r_c"] + WEIGHTS.w_a * terms["r_a"]
    assert np.array_equal(imitation, terms["imitation"])
    assert np.array_equal(adaptive, terms["adaptive"])
    hold, pen = terms["w_hold"] * terms["r_h"], terms["w_pen"] * terms["r_pen"]
    assert np.array_equal(
        terms["w_imitation"] * imitation + terms["w_adaptive"] * adaptive + hold + pen, terms["total"]
    )
    assert np.all(terms["w_hold"] == setting.w_hold) and np.all(terms["w_pen"] == setting.w_pen)


def test_reward_terms_in_range_and_total_is_weighted_sum(cell: tuple[str, float, str]) -> None:
    shape, scale, hand = cell
    for policy in ("replay", "curl"):
        _check_terms(baseline_rollout(policy, shape, scale, hand).trajectory.terms, SETTINGS["ours"])


@pytest.mark.parametrize("setting", list(SETTINGS))
def test_every_setting_weights(setting: str) -> None:
    from mimicgrasp.core.baselines import CurlUntilContactPolicy
    from mimicgrasp.core.rollout import rollout

    # the cube: the curl sinks past the 1 mm free depth into it (1.4 mm), not into the ball
    res = rollout(CurlUntilContactPolicy(), ObjectSpec("cube", 0.75), setting=setting)
    terms = res.trajectory.terms
    _check_terms(terms, SETTINGS[setting])
    phase = np.arange(1, res.reference.n_steps + 1) / res.reference.n_steps
    expected = {
        "imitation": (np.ones_like(phase), np.zeros_like(phase)),
        "adaptation": (np.zeros_like(phase), np.ones_like(phase)),
        "deepmimic": (np.ones_like(phase), np.ones_like(phase)),
        "ours": (np.ones_like(phase), np.minimum(phase / WEIGHTS.phi_trans, 1.0)),  # eq. 5
        "ours-hold": (np.ones_like(phase), np.minimum(phase / WEIGHTS.phi_trans, 1.0)),
        "ours-grip": (np.ones_like(phase), np.minimum(phase / WEIGHTS.phi_trans, 1.0)),
        "ours-track": (np.ones_like(phase), 0.5 * np.minimum(phase / WEIGHTS.phi_trans, 1.0)),
        "pinch": (np.ones_like(phase), np.zeros_like(phase)),
    }[setting]
    assert np.allclose(terms["w_imitation"], expected[0])
    assert np.allclose(terms["w_adaptive"], expected[1])
    # r_pen reads the step's penetration, the one the metric's maximum is taken over.
    depth = res.trajectory.penetration[1:]
    assert np.allclose(
        terms["r_pen"], -np.clip(depth - WEIGHTS.pen_free, 0.0, WEIGHTS.pen_span) / WEIGHTS.pen_span
    )
    assert np.any(terms["r_pen"] < 0.0), "curl sinks past 1 mm into this cube"


def test_hanging_penalty_only_after_phase_0_6() -> None:
    res = baseline_rollout("replay", "sphere", 0.3, "normal")  # the replay never touches it
    terms = res.trajectory.terms
    phase = np.arange(1, res.reference.n_steps + 1) / res.reference.n_steps
    assert np.all(terms["r_a"][phase < WEIGHTS.hang_phase] == 0.0)
    free = ~res.trajectory.touching[1:]
    late = phase >= WEIGHTS.hang_phase
    assert np.allclose(terms["r_a"][late], -WEIGHTS.hang_penalty * free[late].sum(axis=1))


def test_bad_actions_are_refused() -> None:
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    with pytest.raises(InvalidInputError, match="20 finite velocities"):
        env.step(state, np.zeros(N_DOFS - 1))
    with pytest.raises(InvalidInputError, match="finite"):
        env.step(state, np.full(N_DOFS, math.nan))
    one_inf = np.zeros(N_DOFS)
    one_inf[7] = -math.inf
    with pytest.raises(InvalidInputError, match="finite"):
        env.step(state, one_inf)
    # Finite but huge: accepted, and clipped to MAX_DOF_SPEED.
    env.step(state, np.full(N_DOFS, 1e308))
    assert np.all(state.data.ctrl[state.scene.finger_act] == MAX_DOF_SPEED)
    while not state.done:
        env.step(state, np.zeros(N_DOFS))
    with pytest.raises(InvalidInputError, match="episode ended"):
        env.step(state, np.zeros(N_DOFS))


def test_divergence_is_a_domain_error() -> None:
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    state.data.qvel[state.scene.dof_qvel[0]] = 1e9  # an exploding joint
    with pytest.raises(SimulationDiverged, match="diverged"):
        env.step(state, np.zeros(N_DOFS))
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec())
    state.data.qpos[state.scene.object_qpos] = math.nan
    with pytest.raises(SimulationDiverged):
        env.step(state, np.zeros(N_DOFS))


def test_unknown_setting_is_refused() -> None:
    with pytest.raises(InvalidInputError, match="reward setting must be one of"):
        env.reset(np.random.default_rng(0), ObjectSpec(), setting="best")


def test_observe_writes_every_field_where_the_layout_says() -> None:
    # observe() fills the vector by index for speed; assemble() is the layout's definition.
    state, _ = env.reset(np.random.default_rng(4), ObjectSpec("cube", 0.75))
    for _ in range(60):
        env.step(state, np.full(N_DOFS, 1.0))
    s = env.sense(state.scene, state.data)
    joint_vel = np.random.default_rng(5).normal(size=(15, 3))
    q, qd = state.data.qpos[state.scene.dof_qpos], state.data.qvel[state.scene.dof_qvel]
    angle, rate = np.zeros((15, 3)), np.zeros((15, 3))
    for i, (row, col) in enumerate(env.DOF_EULER_SLOT):
        angle[row, col], rate[row, col] = q[i], qd[i]
    expected = observation.assemble(
        {
            "phase": np.array([state.phase]),
            "scale": np.array([0.75]),
            "tip_distance_sum": np.array([np.sum(np.maximum(s.tip_distance, 0.0))]),
            "centroid_distance": np.array([s.centroid_distance]),
            "joint_pos": s.joint_pos,
            "joint_angle": angle,
            "joint_vel": joint_vel,
            "joint_ang_vel": rate,
            "tip_to_surface": s.tip_vec,
        }
    )
    assert np.array_equal(env.observe(state, s, joint_vel), expected)


def test_sense_reads_contacts_as_the_contact_list_says() -> None:
    state, _ = env.reset(np.random.default_rng(6), ObjectSpec("sphere", 0.75))
    for _ in range(80):  # fingers closing on the sphere
        env.step(state, np.full(N_DOFS, 1.5))
    sc, d = state.scene, state.data
    s = env.sense(sc, d)
    touching = np.zeros(5, dtype=bool)
    deepest = 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        if sc.object_geom not in (c.geom1, c.geom2):
            continue
        other = c.geom2 if c.geom1 == sc.object_geom else c.geom1
        if other in sc.tip_geom:
            touching[list(sc.tip_geom).index(other)] = True
        if other in sc.hand_geoms:
            deepest = max(deepest, -c.dist)
    assert touching.any(), "the test needs fingertips on the object"
    assert np.array_equal(s.touching, touching)
    assert s.penetration == deepest


def test_reward_off_gives_the_same_motion() -> None:
    from mimicgrasp.core.baselines import CurlUntilContactPolicy
    from mimicgrasp.core.rollout import rollout

    obj = ObjectSpec("cylinder", 0.75)
    with_r = rollout(CurlUntilContactPolicy(), obj, seed=2)
    without = rollout(CurlUntilContactPolicy(), obj, seed=2, reward=False)
    assert np.array_equal(with_r.trajectory.dof, without.trajectory.dof)
    assert with_r.metrics == without.metrics
    assert without.trajectory.terms == {}
    with pytest.raises(InvalidInputError, match="reward=False"):
        _ = without.episode_return


def test_hold_term_is_the_slip_metric_as_a_reward() -> None:
    """r_h reads the object's drift in the palm frame since lift start, as slip_mm does."""
    from mimicgrasp.core.baselines import CurlUntilContactPolicy
    from mimicgrasp.core.rollout import rollout

    res = rollout(CurlUntilContactPolicy(), ObjectSpec("cube", 0.75), setting="ours-hold")
    terms, ref = res.trajectory.terms, res.reference
    k_lift = int(np.ceil(ref.timeline.lift_start * ref.n_steps - 1e-9))
    assert np.all(terms["r_h"][: k_lift - 1] == 0.0)  # terms[k - 1] belongs to step k
    assert np.any(terms["r_h"][k_lift:] < 0.0)
    drift_m = -terms["r_h"][-1] * WEIGHTS.hold_drift_cap
    assert drift_m == pytest.approx(res.metrics.slip_mm / 1000.0, abs=1e-9)
    w_hold = SETTINGS["ours-hold"].w_hold
    total = terms["imitation"] + terms["w_adaptive"] * terms["adaptive"] + w_hold * terms["r_h"]
    assert np.allclose(terms["total"], total)
