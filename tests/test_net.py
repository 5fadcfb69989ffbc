"""The policy network in the compiled step (core/net.py, _step.c net_forward) against
onnxruntime, and the compiled closed loop (env.run) against the loop of env.step."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from mimicgrasp.core import env
from mimicgrasp.core.errors import InvalidInputError, PolicyOutputError, RolloutTimeout
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.net import PARITY_RAD_S, NetGraph, PolicyNet, compile_graph, probes
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import INPUT_NAME, OUTPUT_NAME, OnnxPolicy, PolicyLoadError
from mimicgrasp.core.rollout import Trajectory, rollout

POLICIES = Path(__file__).resolve().parents[1] / "policies"
SHIPPED = ["default", "paper-imitation", "paper-adaptation", "paper-deepmimic", "paper-ours"]
FIELDS = ("dof", "palm_pos", "object_pos", "object_quat", "touching", "centroid_distance", "penetration")


class PerStep:
    """The same policy through the Policy protocol alone: the rollout's loop of env.step."""

    def __init__(self, policy: OnnxPolicy) -> None:
        self.policy, self.layout = policy, policy.layout

    def reset(self) -> None:
        return None

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.policy.act(obs)


def _same(a: Trajectory, b: Trajectory) -> None:
    for f in FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.terms.keys() == b.terms.keys()
    for k in a.terms:
        assert np.array_equal(a.terms[k], b.terms[k]), k
    assert (a.obs is None) == (b.obs is None)
    if a.obs is not None and b.obs is not None:
        assert np.array_equal(a.obs, b.obs)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_policy_runs_compiled_and_equals_onnxruntime(name: str) -> None:
    policy = OnnxPolicy(POLICIES / f"{name}.onnx")
    assert policy.net is not None
    graph = compile_graph(onnx.load(POLICIES / f"{name}.onnx"), INPUT_NAME, OUTPUT_NAME)
    assert graph is not None
    x = probes(graph)
    want = policy._session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
    got = policy.act_batch(x)
    err = np.abs(got - want).max()
    assert err <= PARITY_RAD_S, err
    assert np.abs(got).max() > 0.5  # the probes reach the head's range, not only zeros
    # one observation and a batch give the same numbers
    assert np.array_equal(policy.act(x[3]), got[3])


def _identity_graph(n: int = 20) -> NetGraph:
    eye = np.eye(n, dtype=np.float32)
    zero = np.zeros(n, dtype=np.float32)
    return NetGraph(
        mean=zero,
        std=np.ones(n, dtype=np.float32),
        clip=(-50.0, 50.0),
        layers=((eye, zero), (eye, zero)),
        phase_index=0,
        phase_scale=0.0,
        steps=(0.0, 0.0),
        ref=np.zeros((2, n), dtype=np.float32),
        scale=1.0,
        bound=(-50.0, 50.0),
    )


def test_the_compiled_tanh_is_within_2e_7_of_tanh() -> None:
    """Identity layers around one tanh: the network's output is the compiled tanh itself."""
    net = PolicyNet(_identity_graph())
    x = np.linspace(-12.0, 12.0, 20 * 2000).astype(np.float32).astype(np.float64).reshape(-1, 20)
    err = np.abs(net.act(x) - np.tanh(x)).max()
    assert err <= 2e-7, err
    assert np.all(np.abs(net.act(x)) <= 1.0)
    assert np.array_equal(net.act(np.zeros(20)), np.zeros(20))


def test_the_head_reads_the_phase_step_and_clips() -> None:
    g = _identity_graph()
    ref = np.arange(3 * 20, dtype=np.float32).reshape(3, 20) / 10.0
    g = replace(g, phase_scale=2.0, steps=(0.0, 1.0), ref=ref, scale=2.0, bound=(-3.0, 3.0))
    net = PolicyNet(g)
    obs = np.zeros(20)
    obs[0] = 0.3  # round(0.6) = step 1; the phase value itself passes the tanh layer too
    expect = np.clip(ref[1] + 2.0 * np.tanh(obs.astype(np.float32)), -3.0, 3.0)
    assert np.allclose(net.act(obs), expect, atol=1e-6)
    obs[0] = 0.9  # round(1.8) = 2, clipped to the steps' 1
    assert np.allclose(net.act(obs)[1:], np.clip(ref[1, 1:], -3.0, 3.0), atol=1e-6)


def test_a_network_past_its_bounds_is_refused() -> None:
    g = _identity_graph()
    with pytest.raises(InvalidInputError, match="at most 1024 wide"):
        PolicyNet(replace(g, layers=((np.zeros((2000, 20), np.float32), np.zeros(2000, np.float32)),)))
    with pytest.raises(InvalidInputError, match="layer 1"):
        PolicyNet(replace(g, layers=(g.layers[0], (np.zeros((20, 7), np.float32), np.zeros(20, np.float32)))))
    with pytest.raises(InvalidInputError, match="phase index 30 of 20"):
        PolicyNet(replace(g, phase_index=30))
    with pytest.raises(InvalidInputError, match="reference table"):
        PolicyNet(replace(g, ref=np.zeros((0, 20), np.float32)))
    with pytest.raises(InvalidInputError, match=r"\[B, 20\]"):
        PolicyNet(g).act(np.zeros((2, 7)))


def _relu_graph() -> onnx.ModelProto:
    w = helper.make_tensor("w", TensorProto.FLOAT, [20, 20], np.eye(20, dtype=np.float32).ravel())
    b = helper.make_tensor("b", TensorProto.FLOAT, [20], np.zeros(20, dtype=np.float32))
    nodes = [
        helper.make_node("Gemm", [INPUT_NAME, "w", "b"], ["h"], transB=1),
        helper.make_node("Relu", ["h"], [OUTPUT_NAME]),
    ]
    graph = helper.make_graph(
        nodes,
        "other",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["batch", 20])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch", 20])],
        [w, b],
    )
    return helper.make_model(graph)


def test_only_the_exporters_graph_is_compiled() -> None:
    assert compile_graph(_relu_graph(), INPUT_NAME, OUTPUT_NAME) is None
    exported = onnx.load(POLICIES / "default.onnx")
    for node in exported.graph.node:  # one activation changed: not the exporter's network
        if node.op_type == "Tanh":
            node.op_type = "Sigmoid"
            break
    assert compile_graph(exported, INPUT_NAME, OUTPUT_NAME) is None
    exported = onnx.load(POLICIES / "default.onnx")
    for node in exported.graph.node:  # a Gemm that scales its product
        if node.op_type == "Gemm":
            node.attribute.append(helper.make_attribute("alpha", 2.0))
            break
    assert compile_graph(exported, INPUT_NAME, OUTPUT_NAME) is None


def test_a_compiled_network_that_disagrees_with_onnxruntime_is_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    real = PolicyNet.act
    monkeypatch.setattr(PolicyNet, "act", lambda self, obs: real(self, obs) + 1e-3)
    with pytest.raises(PolicyLoadError, match=r"differs from onnxruntime by 0\.001 rad/s"):
        OnnxPolicy(POLICIES / "default.onnx")


@pytest.mark.parametrize(
    ("name", "obj", "hand"),
    [
        ("default", ObjectSpec("sphere", 0.75), HandSpec()),
        ("default", ObjectSpec("cube", 1.2, yaw=0.4), HandSpec.from_scale((1.2, 0.9, 1.0, 0.8, 1.1))),
        ("paper-ours", ObjectSpec("cylinder", 0.5), HandSpec()),
    ],
)
def test_the_compiled_closed_loop_is_the_loop_of_env_step_bit_for_bit(
    name: str, obj: ObjectSpec, hand: HandSpec
) -> None:
    policy = OnnxPolicy(POLICIES / f"{name}.onnx")
    for reward, record_obs in ((True, True), (False, False)):
        a = rollout(policy, obj, hand, seed=3, reward=reward, record_obs=record_obs)
        b = rollout(PerStep(policy), obj, hand, seed=3, reward=reward, record_obs=record_obs)
        _same(a.trajectory, b.trajectory)
        assert a.metrics == b.metrics
        assert bool(a.trajectory.terms) == reward


def test_env_run_refuses_a_net_of_another_layout_and_a_finished_episode() -> None:
    paper = OnnxPolicy(POLICIES / "paper-ours.onnx")
    general = OnnxPolicy(POLICIES / "default.onnx")
    assert paper.net is not None and general.net is not None
    state, _ = env.reset(np.random.default_rng(0), ObjectSpec(), layout=general.layout)
    with pytest.raises(InvalidInputError, match="maps 199 -> 20 values; this episode observes 220"):
        env.run(state, paper.net, 5)
    assert state.t == 0
    assert env.run(state, general.net, 500) == state.reference.n_steps  # to the episode's end
    with pytest.raises(InvalidInputError, match="episode ended"):
        env.run(state, general.net, 1)


def test_a_network_with_non_finite_output_is_a_policy_error() -> None:
    g = replace(_identity_graph(220), ref=np.zeros((2, 20), np.float32))
    w = np.zeros((20, 220), np.float32)
    broken = replace(
        g,
        layers=(
            (np.eye(220, dtype=np.float32), np.zeros(220, np.float32)),
            (w, np.full(20, np.nan, np.float32)),
        ),
    )

    class Broken:
        layout = OnnxPolicy(POLICIES / "default.onnx").layout
        net = PolicyNet(broken)

        def reset(self) -> None:
            return None

        def act(self, obs: np.ndarray) -> np.ndarray:
            return self.net.act(obs)

    with pytest.raises(PolicyOutputError, match=r"misshapen actions at control step 1: .* got array\(\[nan"):
        rollout(Broken(), ObjectSpec())


def test_the_compiled_loop_keeps_the_deadline() -> None:
    policy = OnnxPolicy(POLICIES / "default.onnx")
    with pytest.raises(RolloutTimeout, match="control step 0 of 180"):
        rollout(policy, ObjectSpec(), deadline=time.monotonic() - 1.0)
