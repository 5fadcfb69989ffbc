"""The shipped artefacts load on this core: a core change that would invalidate them (new
observation layout, joint order, timestep, reference) fails here, not in production."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mimicgrasp.core.hand import HAND_PRESETS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import rollout
from mimicgrasp.trainer.config import CHAINS, PRESETS, preset_of
from mimicgrasp.trainer.evaluate import components

POLICIES = Path(__file__).resolve().parents[1] / "policies"
SHIPPED = ["default", "paper-imitation", "paper-adaptation", "paper-deepmimic", "paper-ours"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_policy_loads_and_has_a_card(name: str) -> None:
    policy = OnnxPolicy(POLICIES / f"{name}.onnx")
    assert policy.info.name == name
    meta = policy.info.metadata
    assert int(meta["training_steps"]) > 100_000
    assert (POLICIES / f"{name}.md").read_text().strip()  # the card GET /policies serves
    # Every shipped policy is what presets train: `mimicgrasp-train <preset>` (or the chain that
    # names it, `mimicgrasp-train default`) remakes it (docs/TRAINING.md).
    for part in components(meta):
        assert preset_of(json.loads(part["training_config"])) is not None, part["name"]


@pytest.mark.parametrize("hand", ["normal", "short"])
def test_default_policy_holds_the_target_ball(hand: str) -> None:
    """The 7.5 cm ball, the middle of the paper's Table 2 cells: closed on, lifted and held,
    close to the reference, with the fingers on the surface, for the standard and a short hand."""
    res = rollout(
        OnnxPolicy(POLICIES / "default.onnx"), ObjectSpec("sphere", 0.75), HAND_PRESETS[hand], seed=0
    )
    assert res.metrics.hold_success and res.metrics.lift_mm > 80.0
    assert res.metrics.sim >= 0.9
    assert res.metrics.max_penetration_mm <= 2.0


@pytest.mark.parametrize("shape", ["cube", "cylinder"])
def test_default_policy_holds_small_target_objects(shape: str) -> None:
    """The lambda 0.5 cube and cylinder (4 and 3.5 cm), the target cells that the palm-close
    wrist placement failed (Sim 46% on the cube, no cylinder held): held at the wrap's
    depth (docs/DESIGN.md "Wrist")."""
    res = rollout(OnnxPolicy(POLICIES / "default.onnx"), ObjectSpec(shape, 0.5), seed=0)
    assert res.metrics.hold_success
    assert res.metrics.sim >= 0.9
    assert res.metrics.max_penetration_mm <= 2.0


SMALL_AND_LARGE = [("sphere", 0.3), ("cylinder", 0.3), ("cube", 0.4), ("cylinder", 1.2)]


@pytest.mark.parametrize(("shape", "scale"), SMALL_AND_LARGE)
def test_default_policy_holds_small_and_large_objects(shape: str, scale: float) -> None:
    """The 3 cm ball, the 2.1 cm cylinder, the 3.2 cm cube and the 8.4 cm cylinder: one run
    of the size-band teacher alone held none of the first two and the last (docs/TRAINING.md
    "The size-band teacher")."""
    res = rollout(OnnxPolicy(POLICIES / "default.onnx"), ObjectSpec(shape, scale), seed=0)
    assert res.metrics.hold_success
    assert res.metrics.max_penetration_mm <= 2.0
    assert res.metrics.sim >= 0.8


@pytest.mark.parametrize("shape", ["sphere", "cube", "cylinder"])
def test_default_policy_pinches_small_objects(shape: str) -> None:
    """Below the band the wrist places the object between the thumb and index fingertips
    (docs/DESIGN.md "Wrist"): those two hold it, the other three keep the reference's pose and
    touch nothing, and every frame stays within eq. 15's d_min of the reference."""
    res = rollout(OnnxPolicy(POLICIES / "default.onnx"), ObjectSpec(shape, 0.35), seed=1)
    thumb, index, *others = res.metrics.fingertip_contacts
    assert res.metrics.hold_success and thumb > 0.5 and index > 0.5
    assert others == [0.0, 0.0, 0.0]
    assert res.metrics.sim == 1.0


def test_the_default_is_one_network_trained_by_its_chain() -> None:
    """No gate: one network of the general observation layout, whose metadata names the
    stages of `mimicgrasp-train default` (config.CHAINS), each a preset."""
    meta = OnnxPolicy(POLICIES / "default.onnx").info.metadata
    assert "components" not in meta
    assert [s["preset"] for s in json.loads(meta["stages"])] == list(CHAINS["default"][1])
    assert (
        OnnxPolicy(POLICIES / "default.onnx").layout.name == PRESETS[CHAINS["default"][1][-1]][1].obs_layout
    )
    assert preset_of(json.loads(meta["training_config"])) == CHAINS["default"][1][-1]


@pytest.mark.parametrize(("hand", "shape", "scale"), [("long", "cylinder", 0.5), ("short", "cylinder", 1.0)])
def test_default_policy_holds_what_the_retargeted_hands_dropped(hand: str, shape: str, scale: float) -> None:
    """The long hand's 3.5 cm and the short hand's 7 cm cylinder, which one run of the
    size-band teacher alone dropped (docs/TRAINING.md "The size-band teacher")."""
    res = rollout(OnnxPolicy(POLICIES / "default.onnx"), ObjectSpec(shape, scale), HAND_PRESETS[hand], seed=0)
    assert res.metrics.hold_success
    assert res.metrics.max_penetration_mm <= 2.0


def test_default_policy_holds_the_large_cube_over_an_edge() -> None:
    """The 9.6 cm cube (lambda 1.2): square to its faces the default held it in 1 of 10
    episodes; from above over an edge (approach.over_edge_rolls) it lifts and holds it."""
    res = rollout(OnnxPolicy(POLICIES / "default.onnx"), ObjectSpec("cube", 1.2), seed=0)
    assert res.approach is not None and abs(abs(res.approach.roll) - 0.7853981633974483) < 1e-9
    assert res.metrics.hold_success and res.metrics.lift_mm > 60.0  # of the 100 mm lift
    assert res.metrics.max_penetration_mm <= 2.0
    assert res.metrics.sim >= 0.7
