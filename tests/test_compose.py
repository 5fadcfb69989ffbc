"""Size-gated composition (trainer/compose.py): one graph, the inner run's policy inside the
lambda band and the outer run's outside it, with both runs named in the metadata and card."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mimicgrasp.core import env
from mimicgrasp.core.hand import HAND_PRESETS, HandSpec
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.observation import OBS_SIZE, SLICES
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import rollout
from mimicgrasp.trainer.compose import compose, main
from mimicgrasp.trainer.config import PRESETS, preset_of
from mimicgrasp.trainer.evaluate import components, model_card
from mimicgrasp.trainer.export import export_run
from mimicgrasp.trainer.train import train

BAND = (0.475, 1.075)


@pytest.fixture(scope="module")
def three(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three one-update smoke runs with different seeds (so different networks), each
    exported alone."""
    root = tmp_path_factory.mktemp("runs")
    folders = []
    for seed in (0, 1, 2):
        cfg = replace(PRESETS["smoke"][1], out_dir=str(root), name=f"s{seed}", seed=seed, total_steps=4 * 180)
        run = train(cfg)
        export_run(run, cfg)
        folders.append(run)
    return folders


@pytest.fixture(scope="module")
def runs(three: list[Path]) -> tuple[Path, Path, Path]:
    """Two runs and their size-gated composition."""
    out = compose(three[0], three[1], BAND, "both", three[0].parent / "both.onnx")
    return three[0], three[1], out


@pytest.fixture(scope="module")
def hand_gated(three: list[Path]) -> Path:
    """s0 in the band for the standard hand, s2 in the band for every other hand, s1 outside."""
    return compose(three[0], three[1], BAND, "all3", three[0].parent / "all3.onnx", hands_run=three[2])


@pytest.fixture(scope="module")
def five(three: list[Path]) -> list[Path]:
    """The three runs, a fourth (seed 3) and a fifth (seed 4), for the runs above the band."""
    more = []
    for seed in (3, 4):
        cfg = replace(
            PRESETS["smoke"][1], out_dir=str(three[0].parent), name=f"s{seed}", seed=seed, total_steps=4 * 180
        )
        run = train(cfg)
        export_run(run, cfg)
        more.append(run)
    return [*three, *more]


@pytest.fixture(scope="module")
def four(five: list[Path]) -> list[Path]:
    return five[:4]


@pytest.fixture(scope="module")
def above_gated(four: list[Path]) -> Path:
    """hand_gated's runs, and s3 above the band: s1 then acts below it only."""
    out = four[0].parent / "all4.onnx"
    return compose(four[0], four[1], BAND, "all4", out, hands_run=four[2], above_run=four[3])


def _alone(run: Path) -> OnnxPolicy:
    return OnnxPolicy(run / f"{run.name}.onnx")


def test_the_band_picks_the_inner_policy_and_elsewhere_the_outer(runs: tuple[Path, Path, Path]) -> None:
    inner_run, outer_run, both = runs
    obs = np.random.default_rng(0).normal(size=(8, OBS_SIZE)).astype(np.float32)
    lams = np.array([0.3, 0.474, 0.475, 0.75, 1.0, 1.075, 1.076, 1.2], np.float32)
    obs[:, SLICES["scale"].start] = lams
    got = OnnxPolicy(both).act_batch(obs)
    inner, outer = _alone(inner_run).act_batch(obs), _alone(outer_run).act_batch(obs)
    assert not np.allclose(inner, outer)  # the two runs' networks do differ
    inside = (lams >= BAND[0]) & (lams <= BAND[1])
    assert inside.tolist() == [False, False, True, True, True, True, False, False]
    np.testing.assert_allclose(got[inside], inner[inside], atol=1e-6)
    np.testing.assert_allclose(got[~inside], outer[~inside], atol=1e-6)


def _acts_as_along_its_rollout(
    composed: OnnxPolicy, alone: OnnxPolicy, obj: ObjectSpec, hand: HandSpec
) -> None:
    """At every control step of ``alone``'s rollout, one observation at a time (the graph's
    single-run branch, as a grasp runs it), the composition acts as ``alone`` does, to the
    float32 rounding of its separately optimised branch; and a whole grasp through it ends
    within a fraction of a degree of ``alone``'s."""
    seen = rollout(alone, obj, hand, seed=3, record_obs=True, reward=False)
    assert seen.trajectory.obs is not None
    for obs in seen.trajectory.obs[:-1]:
        np.testing.assert_allclose(composed.act(obs), alone.act(obs), atol=1e-6)
    through = rollout(composed, obj, hand, seed=3, reward=False)
    np.testing.assert_allclose(through.trajectory.dof[-1], seen.trajectory.dof[-1], atol=1e-3)


@pytest.mark.parametrize(("scale", "which"), [(0.75, 0), (0.3, 1), (1.2, 1)])
def test_a_rollout_through_the_composition_is_that_runs_rollout(
    runs: tuple[Path, Path, Path], scale: float, which: int
) -> None:
    _acts_as_along_its_rollout(
        OnnxPolicy(runs[2]), _alone(runs[which]), ObjectSpec("cube", scale), HandSpec()
    )


def test_metadata_and_card_name_both_runs(runs: tuple[Path, Path, Path]) -> None:
    meta = OnnxPolicy(runs[2]).info.metadata
    parts = components(meta)
    assert [p["name"] for p in parts] == ["s0", "s1"]
    assert parts[0]["scale_band"] == list(BAND) and parts[1]["scale_band"] == "outside"
    assert int(meta["training_steps"]) == sum(int(p["training_steps"]) for p in parts) == 2 * 4 * 180
    # Each run's own config is kept: both are the smoke preset but for their length (and seed).
    assert all(preset_of(json.loads(p["training_config"])) is None for p in parts)
    first = json.loads(parts[0]["training_config"])
    assert preset_of({**first, "total_steps": PRESETS["smoke"][1].total_steps}) == "smoke"
    card = model_card(str(runs[2]), {}, sphere_only=True, measured_with="0.1.0+test")
    assert "composed of 2 runs" in card and "`s0` (lambda in [0.475, 1.075])" in card
    assert "`s1` (lambda outside the band)" in card and "measured with code 0.1.0+test" in card
    # A single run's card has no composition line.
    assert components(_alone(runs[0]).info.metadata)[0]["scale_band"] == "all"
    assert "composed" not in model_card(str(runs[0] / "s0.onnx"), {}, True, "0.1.0+test")


def test_bad_bands_and_missing_runs_are_refused(runs: tuple[Path, Path, Path], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"band must be 0 < lo < hi \(lambda\), got \(1.0, 0.5\)"):
        compose(runs[0], runs[1], (1.0, 0.5), "x", tmp_path / "x.onnx")
    with pytest.raises(FileNotFoundError, match="outer run '/nonexistent'"):
        args = ["--band", "0.5", "1", "--name", "x", "--out", str(tmp_path / "x.onnx")]
        main([str(runs[0]), "/nonexistent", *args])
    assert not (tmp_path / "x.onnx").exists()


# Hands the gate must call standard (within 1% in every segment it sees, or different only in
# the distal segments it cannot see) and hands it must not.
STANDARD = {
    "standard": HandSpec(),
    "0.5% longer": HandSpec.from_scale(1.005),
    "distal only": HandSpec.from_scale([[1.0, 1.0, 1.3]] * 5),
}
OTHER = {
    "short": HAND_PRESETS["short"],
    "long": HAND_PRESETS["long"],
    "mixed": HAND_PRESETS["mixed"],
    "2% shorter": HandSpec.from_scale(0.98),
    "one finger": HandSpec.from_scale([1.0, 1.0, 1.0, 1.0, 1.1]),
}


def _first_obs(hand: HandSpec, scale: float) -> np.ndarray:
    _, obs = env.reset(np.random.default_rng(0), ObjectSpec("sphere", scale), hand, load_default_reference())
    return obs.astype(np.float32)


def test_the_hand_gate_picks_by_the_hand_the_observation_shows(three: list[Path], hand_gated: Path) -> None:
    gated = OnnxPolicy(hand_gated)
    s0, s1, s2 = (_alone(r) for r in three)
    for hands, inside in ((STANDARD, s0), (OTHER, s2)):
        for name, hand in hands.items():
            obs = np.stack([_first_obs(hand, 0.75), _first_obs(hand, 0.3), _first_obs(hand, 1.2)])
            got = gated.act_batch(obs)
            np.testing.assert_allclose(got[0], inside.act_batch(obs[:1])[0], atol=1e-6, err_msg=name)
            np.testing.assert_allclose(got[1:], s1.act_batch(obs[1:]), atol=1e-6, err_msg=name)
    assert not np.allclose(s0.act_batch(obs[:1]), s2.act_batch(obs[:1]))  # the two do differ


@pytest.mark.parametrize(("hand", "which"), [("normal", 0), ("short", 2), ("mixed", 2)])
def test_a_rollout_through_the_hand_gate_is_that_runs_rollout(
    three: list[Path], hand_gated: Path, hand: str, which: int
) -> None:
    obj, spec = ObjectSpec("cylinder", 0.75), HAND_PRESETS[hand]
    _acts_as_along_its_rollout(OnnxPolicy(hand_gated), _alone(three[which]), obj, spec)


def test_the_hand_gated_card_and_metadata_name_all_three_runs(hand_gated: Path) -> None:
    meta = OnnxPolicy(hand_gated).info.metadata
    parts = components(meta)
    assert [(p["name"], p["scale_band"], p["hands"]) for p in parts] == [
        ("s0", list(BAND), "standard"),
        ("s2", list(BAND), "retargeted"),
        ("s1", "outside", "all"),
    ]
    assert int(meta["training_steps"]) == 3 * 4 * 180
    card = model_card(str(hand_gated), {}, sphere_only=True, measured_with="0.1.0+test")
    assert "composed of 3 runs in one graph, chosen by the object's size lambda and the hand's size" in card
    assert "`s0` (lambda in [0.475, 1.075], the standard hand)" in card
    assert "`s2` (lambda in [0.475, 1.075], every other hand)" in card


def test_a_missing_hands_run_is_refused(three: list[Path], tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="hands run '/nonexistent'"):
        args = ["--band", "0.5", "1", "--hands", "/nonexistent", "--name", "x"]
        main([str(three[0]), str(three[1]), *args, "--out", str(tmp_path / "x.onnx")])
    assert not (tmp_path / "x.onnx").exists()


def test_runs_with_different_action_heads_are_refused(three: list[Path], tmp_path: Path) -> None:
    """The graph applies one action head to the chosen run's output, so a run that acts in raw
    velocities cannot join runs that correct the reference's."""
    cfg = replace(PRESETS["smoke"][1], out_dir=str(tmp_path), name="raw", residual=False, total_steps=4 * 180)
    raw = train(cfg)
    with pytest.raises(ValueError, match="the hands run's action head differs from the inner run's"):
        compose(three[0], three[1], BAND, "x", tmp_path / "x.onnx", hands_run=raw)
    assert not (tmp_path / "x.onnx").exists()


def test_the_above_run_acts_above_the_band_and_the_outer_run_below_it(
    four: list[Path], above_gated: Path
) -> None:
    gated = OnnxPolicy(above_gated)
    s0, s1, s2, s3 = (_alone(r) for r in four)
    lams = [0.3, 0.474, 0.75, 1.075, 1.076, 1.2]
    for hand, inside in ((HandSpec(), s0), (HAND_PRESETS["short"], s2)):
        obs = np.stack([_first_obs(hand, lam) for lam in lams])
        expected = [s1, s1, inside, inside, s3, s3]
        got = gated.act_batch(obs)  # a mixed batch: every run at once, picked per row
        for row, (lam, run) in enumerate(zip(lams, expected, strict=True)):
            np.testing.assert_allclose(
                got[row], run.act_batch(obs[row : row + 1])[0], atol=1e-6, err_msg=str(lam)
            )
    assert not np.allclose(s1.act_batch(obs[-1:]), s3.act_batch(obs[-1:]))  # the two do differ


@pytest.mark.parametrize(
    ("scale", "hand", "which"), [(1.2, "normal", 3), (1.2, "long", 3), (0.3, "normal", 1)]
)
def test_a_rollout_on_either_side_of_the_band_is_that_runs_rollout(
    four: list[Path], above_gated: Path, scale: float, hand: str, which: int
) -> None:
    obj, spec = ObjectSpec("sphere", scale), HAND_PRESETS[hand]
    _acts_as_along_its_rollout(OnnxPolicy(above_gated), _alone(four[which]), obj, spec)


def test_the_card_and_metadata_name_the_runs_below_and_above_the_band(above_gated: Path) -> None:
    meta = OnnxPolicy(above_gated).info.metadata
    parts = components(meta)
    assert [(p["name"], p["scale_band"], p["hands"]) for p in parts] == [
        ("s0", list(BAND), "standard"),
        ("s2", list(BAND), "retargeted"),
        ("s1", "below", "all"),
        ("s3", "above", "all"),
    ]
    assert int(meta["training_steps"]) == 4 * 4 * 180
    card = model_card(str(above_gated), {}, sphere_only=True, measured_with="0.1.0+test")
    assert "composed of 4 runs in one graph" in card
    assert "`s1` (lambda below the band)" in card and "`s3` (lambda above the band)" in card


def test_a_missing_above_run_is_refused(three: list[Path], tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="above run '/nonexistent'"):
        args = ["--band", "0.5", "1", "--above", "/nonexistent", "--name", "x"]
        main([str(three[0]), str(three[1]), *args, "--out", str(tmp_path / "x.onnx")])
    assert not (tmp_path / "x.onnx").exists()


@pytest.fixture(scope="module")
def five_gated(five: list[Path]) -> Path:
    """above_gated's runs, with s4 above the band for every hand but the standard one."""
    out = five[0].parent / "all5.onnx"
    return compose(five[0], five[1], BAND, "all5", out, five[2], above_run=five[3], above_hands_run=five[4])


def test_above_the_band_the_hand_gate_picks_too(five: list[Path], five_gated: Path) -> None:
    gated = OnnxPolicy(five_gated)
    s0, s1, s2, s3, s4 = (_alone(r) for r in five)
    lams = [0.3, 0.75, 1.2]
    for hand, expected in ((HandSpec(), [s1, s0, s3]), (HAND_PRESETS["long"], [s1, s2, s4])):
        obs = np.stack([_first_obs(hand, lam) for lam in lams])
        got = gated.act_batch(obs)
        for row, run in enumerate(expected):
            alone = run.act_batch(obs[row : row + 1])[0]
            np.testing.assert_allclose(got[row], alone, atol=1e-6, err_msg=str(lams[row]))
            # One observation at a time: the single-run branch.
            np.testing.assert_allclose(gated.act_batch(obs[row : row + 1])[0], alone, atol=1e-6)
    assert not np.allclose(s3.act_batch(obs[-1:]), s4.act_batch(obs[-1:]))  # the two do differ
    parts = components(OnnxPolicy(five_gated).info.metadata)
    assert [(p["name"], p["scale_band"], p["hands"]) for p in parts] == [
        ("s0", list(BAND), "standard"),
        ("s2", list(BAND), "retargeted"),
        ("s1", "below", "all"),
        ("s3", "above", "standard"),
        ("s4", "above", "retargeted"),
    ]
    card = model_card(str(five_gated), {}, sphere_only=True, measured_with="0.1.0+test")
    assert "`s3` (lambda above the band, the standard hand)" in card
    assert "`s4` (lambda above the band, every other hand)" in card


def test_a_run_that_fills_two_regions_is_one_network_counted_once(three: list[Path]) -> None:
    """The 30-minute chain's shape: s0 inside the band and above it, s1 below. s0 is loaded
    once, so the graph holds two networks, its steps count once, and the setting names do
    not repeat; it still acts as s0 on both sides of s1."""
    out = compose(three[0], three[1], BAND, "twice", three[0].parent / "twice.onnx", above_run=three[0])
    policy = OnnxPolicy(out)
    meta = policy.info.metadata
    assert int(meta["training_steps"]) == 2 * 4 * 180
    assert meta["reward_setting"] == "ours"
    assert [(p["name"], p["scale_band"]) for p in components(meta)] == [
        ("s0", list(BAND)),
        ("s0", "above"),
        ("s1", "below"),
    ]
    s0, s1 = _alone(three[0]), _alone(three[1])
    obs = np.stack([_first_obs(HandSpec(), lam) for lam in (0.3, 0.75, 1.2)])
    got = policy.act_batch(obs)
    for row, run in enumerate((s1, s0, s0)):
        np.testing.assert_allclose(got[row], run.act_batch(obs[row : row + 1])[0], atol=1e-6)
