"""ONNX export: checker, parity with torch, metadata, refusal of mismatched policies."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from mimicgrasp.core.baselines import ReplayPolicy
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.observation import OBS_SIZE
from mimicgrasp.core.policy import PREFIX, OnnxPolicy, PolicyLoadError, core_contract
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import rollout
from mimicgrasp.trainer.config import PRESETS
from mimicgrasp.trainer.export import PARITY_ATOL, export_onnx, parity_error
from mimicgrasp.trainer.model import ActorCritic
from mimicgrasp.trainer.train import build_model


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[ActorCritic, Path]:
    torch.manual_seed(0)
    model = build_model(PRESETS["smoke"][1])
    # A non-trivial normaliser and actor, so that parity tests every part of the graph.
    recorded = rollout(ReplayPolicy(), ObjectSpec("cube", 0.6), record_obs=True).trajectory.obs
    assert recorded is not None
    model.norm.update(torch.as_tensor(recorded))
    with torch.no_grad():
        for p in model.actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    path = export_onnx(model, tmp_path_factory.mktemp("policy") / "p.onnx", {"name": "p", "version": "1"})
    return model, path


def test_checker_passes_and_metadata_is_there(exported: tuple[ActorCritic, Path]) -> None:
    _, path = exported
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    meta = {p.key: p.value for p in proto.metadata_props}
    for key, value in core_contract().items():
        assert meta[PREFIX + key] == value
    assert json.loads(meta[PREFIX + "dof_names"])[0] == "thumb_cmc_abd"
    assert json.loads(meta[PREFIX + "obs_layout"])["size"] == OBS_SIZE


def test_act_from_many_threads_equals_the_batch(exported: tuple[ActorCritic, Path]) -> None:
    """act() runs through per-thread bound buffers: concurrent callers never see each
    other's observations, and each answer is act_batch's."""
    from concurrent.futures import ThreadPoolExecutor

    policy = OnnxPolicy(exported[1])
    obs = np.random.default_rng(3).normal(size=(64, OBS_SIZE))
    expected = policy.act_batch(obs)
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda k: (k, [policy.act(obs[k]) for _ in range(20)]), range(64)))
    for k, answers in got:
        for a in answers:
            assert a.dtype == np.float64 and np.array_equal(a, expected[k]), k


def test_dynamic_batch_axis(exported: tuple[ActorCritic, Path]) -> None:
    _, path = exported
    pol = OnnxPolicy(path)
    for b in (1, 7, 64):
        assert pol.act_batch(np.zeros((b, OBS_SIZE))).shape == (b, 20)


def test_parity_on_random_and_recorded_observations(exported: tuple[ActorCritic, Path]) -> None:
    model, path = exported
    rng = np.random.default_rng(1)
    random_obs = rng.normal(size=(256, OBS_SIZE)).astype(np.float32)
    random_obs[:, 0] = rng.uniform(0, 1, 256)  # phases across the whole clip
    assert parity_error(model, path, random_obs) <= PARITY_ATOL
    recorded = rollout(ReplayPolicy(), ObjectSpec("sphere", 0.9), record_obs=True).trajectory.obs
    assert recorded is not None
    assert parity_error(model, path, recorded.astype(np.float32)) <= PARITY_ATOL


def test_residual_head_replays_the_reference_at_zero_action(tmp_path: Path) -> None:
    model = build_model(PRESETS["smoke"][1])
    with torch.no_grad():
        for p in model.actor.parameters():
            p.zero_()
    path = export_onnx(model, tmp_path / "zero.onnx", {"name": "zero"})
    ref = load_default_reference()
    res = rollout(OnnxPolicy(path), ObjectSpec("sphere", 0.75, solid=False))
    assert res.metrics.sim == 1.0
    assert np.allclose(res.trajectory.dof[-1], ref.dof[-1], atol=0.05)


def _tamper(src: Path, dst: Path, key: str, value: str | None) -> Path:
    proto = onnx.load(str(src))
    props = [p for p in proto.metadata_props if p.key != PREFIX + key]
    del proto.metadata_props[:]
    for p in props:
        proto.metadata_props.add(key=p.key, value=p.value)
    if value is not None:
        proto.metadata_props.add(key=PREFIX + key, value=value)
    onnx.save(proto, str(dst))
    return dst


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("obs_layout_hash", "0000", "another observation layout.*0000.*paper"),
        ("dof_names", json.dumps(["a"] * 20), "dof_names: expected"),
        ("control_dt", "0.01", "control_dt: expected"),
        ("reference", "other:1234", "reference: expected"),
        ("format", None, "is not a MimicGrasp policy"),
    ],
)
def test_mismatched_policy_is_refused(
    exported: tuple[ActorCritic, Path], tmp_path: Path, key: str, value: str | None, message: str
) -> None:
    bad = _tamper(exported[1], tmp_path / "bad.onnx", key, value)
    with pytest.raises(PolicyLoadError, match=message):
        OnnxPolicy(bad)


def test_corrupt_and_truncated_files_are_refused(exported: tuple[ActorCritic, Path], tmp_path: Path) -> None:
    data = exported[1].read_bytes()
    (tmp_path / "trunc.onnx").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.onnx").write_bytes(b"not an onnx file")
    for name in ("trunc.onnx", "junk.onnx", "missing.onnx"):
        with pytest.raises(PolicyLoadError, match="cannot load policy"):
            OnnxPolicy(tmp_path / name)
