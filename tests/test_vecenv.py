"""The trainer's batched environments: task draws, per-episode reward settings, and what
happens when an episode's physics breaks or a worker fails."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.reward import SETTINGS, TERM_NAMES
from mimicgrasp.core.wrist import PINCH_BELOW_SCALE
from mimicgrasp.trainer.config import PRESETS, TaskConfig, episode_setting, run_settings
from mimicgrasp.trainer.train import check_settings
from mimicgrasp.trainer.vecenv import FAILURE_REWARD, VecEnv, sample_task

from .conftest import starve_arena

# Every episode the lambda 0.75 ball on the normal hand, as starve_arena builds it.
BALL = TaskConfig(shapes=("sphere",), scale_range=(0.75, 0.75), hand_randomisation=0.0, offset_jitter_m=0.0)


def _reference_actions(n_envs: int) -> np.ndarray:
    """The reference's own DoF velocities, per control step, for every environment."""
    ref = load_default_reference()
    return np.repeat(ref.velocity[: ref.n_steps, None, :], n_envs, axis=1)


def test_an_episode_whose_physics_breaks_ends_and_the_environment_goes_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """MuJoCo's fatal error mid-episode (a real one: the arena runs out) is a terminal step
    with the lowest reward, counted; the environment starts over, and training would go on."""
    starve_arena(monkeypatch, ObjectSpec("sphere", 0.75))
    actions = _reference_actions(2)
    failed_at: dict[int, int] = {}
    with VecEnv(2, 0, BALL, "ours", seed=0) as vec:
        first = vec.reset()
        for t, a in enumerate(actions):
            batch = vec.step(a)
            assert np.isfinite(batch.reward).all() and not batch.episodes
            assert batch.failures == int(batch.done.sum())  # every episode ends by failing
            for i in np.flatnonzero(batch.done):
                failed_at.setdefault(int(i), t)
                assert batch.reward[i] == FAILURE_REWARD
                assert batch.terms[i, TERM_NAMES.index("total")] == FAILURE_REWARD
                # The next observation is the new episode's first: phase 0, as at the reset.
                assert batch.obs[i, 0] == pytest.approx(0.0) and first[i, 0] == pytest.approx(0.0)
            if len(failed_at) == 2:
                break
    assert sorted(failed_at) == [0, 1] and all(10 < t < len(actions) - 1 for t in failed_at.values())


def test_a_worker_error_reaches_the_trainer_with_its_traceback() -> None:
    actions = _reference_actions(2)[0].copy()
    actions[1, 3] = np.nan  # the environment refuses non-finite velocities
    with VecEnv(2, 1, BALL, "ours", seed=0) as vec:
        vec.reset()
        with pytest.raises(RuntimeError, match=r"(?s)environment worker 0 failed:.*finite velocities"):
            vec.step(actions)


def test_uniform_hands_are_whole_hands_and_leave_other_runs_draws_alone() -> None:
    """A task with uniform_hand_share draws smaller and larger hands (every finger and segment
    one scale, in finger_scale_range); a task without it draws exactly what it drew before
    the share existed, so that older runs remake."""
    whole = TaskConfig(hand_randomisation=1.0, uniform_hand_share=1.0, finger_scale_range=(0.7, 1.3))
    rng = np.random.default_rng(0)
    scales = []
    for _ in range(50):
        _, hand, _ = sample_task(rng, whole)
        flat = {v for row in hand.finger_scale for v in row}
        assert len(flat) == 1
        scales.append(flat.pop())
    assert min(scales) >= 0.7 and max(scales) <= 1.3 and max(scales) - min(scales) > 0.4

    per_finger = TaskConfig(hand_randomisation=1.0)
    rng = np.random.default_rng(3)
    _, hand, _ = sample_task(rng, per_finger)
    rng = np.random.default_rng(3)
    rng.choice(list(per_finger.shapes)), rng.uniform(0.5, 1.0), rng.uniform(0.0, 0.0, 2)
    assert rng.random() < 1.0
    expected = [round(float(v), 2) for v in rng.uniform(0.7, 1.3, 5)]
    assert [row[0] for row in hand.finger_scale] == expected
    assert len({row[0] for row in hand.finger_scale}) == 5


def test_a_task_can_reward_pinched_and_large_objects_with_their_own_settings() -> None:
    """pinch_setting rewards the episodes the wrist pinches, large_setting those above
    large_from, the run's setting the rest; the environments reset with each episode's
    setting, the export names them all, and a setting that does not exist is refused."""
    task = TaskConfig(scale_range=(0.25, 1.35), pinch_setting="pinch", large_setting="ours-track")
    assert episode_setting(task, "ours-grip", 0.3) == "pinch"
    assert episode_setting(task, "ours-grip", PINCH_BELOW_SCALE) == "ours-grip"
    assert episode_setting(task, "ours-grip", 1.075) == "ours-grip"
    assert episode_setting(task, "ours-grip", 1.2) == "ours-track"
    assert {episode_setting(TaskConfig(), "ours", s) for s in (0.3, 0.75, 1.2)} == {"ours"}
    assert run_settings(task, "ours-grip") == "ours-grip+ours-track+pinch"
    assert run_settings(TaskConfig(), "ours") == "ours"

    with VecEnv(8, 0, task, "ours-grip", seed=0) as vec:
        vec.reset()
        (shard,) = vec._shards
        by_setting = {st.setting.name for st in shard.states}
        for st, (obj, _) in zip(shard.states, shard.specs, strict=True):
            assert st.setting is SETTINGS[episode_setting(task, "ours-grip", obj.scale)]
    assert len(by_setting) >= 2  # eight draws over [0.25, 1.35] span more than one region

    bad = replace(PRESETS["smoke"][1], task=replace(task, large_setting="ours-typo"))
    with pytest.raises(ValueError, match=r"task.large_setting must be one of .*'ours-typo'"):
        check_settings(bad)


def test_prefetched_episodes_are_the_same_bit_for_bit() -> None:
    """The next episodes prepared in the background thread are those the environments would
    start themselves: the same draws (objects of every form, hands, approaches), the same
    observations, rewards and episode metrics, over two episodes of each environment."""
    from mimicgrasp.trainer.config import GENERAL_TASK

    actions = _reference_actions(4)
    runs = []
    for prefetch in (False, True):
        with VecEnv(4, 2, GENERAL_TASK, "ours-grip", seed=5, layout="general", prefetch=prefetch) as vec:
            obs, rewards, episodes = [vec.reset()], [], []
            for _ in range(2):
                for a in actions:
                    batch = vec.step(a)
                    obs.append(batch.obs)
                    rewards.append(batch.reward)
                    episodes += batch.episodes
            runs.append((np.array(obs), np.array(rewards), episodes, [vec._shards[0].specs[0]]))
    (obs_a, rew_a, ep_a, spec_a), (obs_b, rew_b, ep_b, spec_b) = runs
    assert len(ep_a) == 8 and ep_a == ep_b and spec_a == spec_b
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
