"""ONNX export: the deterministic policy with its normaliser and action head in the graph,
a dynamic batch axis, and the metadata the core checks at load time."""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
import onnx
import torch

from mimicgrasp.core.observation import PAPER, Layout
from mimicgrasp.core.policy import INPUT_NAME, OUTPUT_NAME, PREFIX, OnnxPolicy, core_contract, record_digest

from .config import TrainConfig, run_settings
from .model import ActorCritic, DeterministicPolicy
from .train import build_model
from .version import code_version

PARITY_ATOL = 1e-5
OPSET = 17
# torch deprecates the TorchScript exporter (dynamo=False, since 2.9) and torch.jit, which the
# composition scripts so that its If branches reach the graph; the pinned torch (2.13) has
# both, and docs/TRAINING.md "Export" says what moving off them takes. Their deprecation
# warnings are expected inside legacy_export() and are left alone everywhere else.
_EXPECTED_DEPRECATIONS = (
    r"You are using the legacy TorchScript-based ONNX export",
    r"The feature will be removed",
    r"`torch\.jit\.\w+` is deprecated",
)


@contextmanager
def legacy_export() -> Iterator[None]:
    """Silence the deprecation warnings of the TorchScript export path, and only those."""
    with warnings.catch_warnings():
        for message in _EXPECTED_DEPRECATIONS:
            warnings.filterwarnings("ignore", message=message, category=DeprecationWarning)
        yield


def _layout(model: ActorCritic | torch.nn.Module) -> Layout:
    """The observation layout of what is exported (a composition's runs are paper's)."""
    return getattr(model, "layout", PAPER)


def _exported(model: ActorCritic | torch.nn.Module) -> torch.nn.Module:
    """What the graph holds: a trained model's deterministic policy, or a module that is one
    already."""
    return (DeterministicPolicy(model) if isinstance(model, ActorCritic) else model).eval()


def export_onnx(model: ActorCritic | torch.nn.Module, path: Path, extra: dict[str, str]) -> Path:
    """Write ``path`` and its digest ``<path>.sha256`` (checked at load); the graph maps raw
    observations [B, layout size] to velocities [B, 20]."""
    policy = _exported(model)
    layout = _layout(model)
    dummy = torch.zeros(2, layout.size)
    with legacy_export():
        torch.onnx.export(
            policy,
            (dummy,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
    proto = onnx.load(str(path))
    meta = {**core_contract(layout=layout), "obs_layout": json.dumps(layout.document()), **extra}
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = PREFIX + key, value
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(path))
    record_digest(path)
    return path


def parity_error(model: ActorCritic | torch.nn.Module, path: Path, obs: np.ndarray) -> float:
    """Largest |torch - onnxruntime| over a batch of observations float [B, layout size]."""
    policy = _exported(model)
    with torch.no_grad():
        expected = policy(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    got = OnnxPolicy(path).act_batch(obs)
    return float(np.max(np.abs(expected - got)))


def load_run(run: Path, cfg: TrainConfig) -> tuple[ActorCritic, dict[str, str]]:
    """A finished run's trained model, and the metadata that says how it was trained."""
    model = build_model(cfg)
    ck = torch.load(run / "checkpoint.pt", weights_only=True)  # tensors and numbers only
    model.load_state_dict(ck["model"])
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    return model, {
        "name": cfg.name,
        "reward_setting": run_settings(cfg.task, cfg.setting),
        "training_steps": str(ck["steps"]),
        "training_wall_s": f"{ck['wall']:.0f}",
        "training_machine": summary.get("machine", ""),
        "training_config": json.dumps(asdict(cfg)),
        "code_version": summary.get("code_version") or _exported_code_version(run / f"{cfg.name}.onnx"),
        "torch_version": torch.__version__,
    }


def _exported_code_version(path: Path) -> str:
    """For runs from before summary.json recorded the code they started with: the version
    their first export named, else the running code's."""
    if path.exists():
        for entry in onnx.load(str(path), load_external_data=False).metadata_props:
            if entry.key == PREFIX + "code_version":
                return entry.value
    return code_version()


def export_checked(model: ActorCritic | torch.nn.Module, path: Path, extra: dict[str, str]) -> Path:
    """``export_onnx`` with the version stamps, failing unless onnxruntime agrees with torch on
    64 random observations."""
    path = export_onnx(model, path, {"version": time.strftime("%Y%m%d", time.gmtime()), **extra})
    rng = np.random.default_rng(0)
    err = parity_error(model, path, rng.normal(size=(64, _layout(model).size)).astype(np.float32))
    if err > PARITY_ATOL:
        raise RuntimeError(f"torch-vs-onnxruntime parity failed: max error {err:.2e} > {PARITY_ATOL}")
    return path


def export_chain(name: str, stages: list[tuple[Path, TrainConfig]], path: Path) -> Path:
    """A chain's policy (config.CHAINS): its last stage's network, named ``name``, with every
    stage's preset, steps, minutes and code version in the metadata (``stages``)."""
    parts: list[dict[str, str | int | float]] = []
    versions: set[str] = set()
    steps, wall = 0, 0.0
    for run, cfg in stages:
        _, meta = load_run(run, cfg)
        steps += int(meta["training_steps"])
        wall += float(meta["training_wall_s"])
        versions.add(meta["code_version"])
        parts.append(
            {
                "preset": cfg.name,
                "steps": int(meta["training_steps"]),
                "minutes": round(float(meta["training_wall_s"]) / 60, 1),
                "code_version": meta["code_version"],
            }
        )
    model, meta = load_run(*stages[-1])
    meta = {
        **meta,
        "name": name,
        "stages": json.dumps(parts),
        "code_version": " + ".join(sorted(versions)),  # one, as train_chain runs every stage
        "training_steps": str(steps),
        "training_wall_s": f"{wall:.0f}",
    }
    return export_checked(model, path, meta)


def export_run(run: Path, cfg: TrainConfig) -> Path:
    """Export a finished run's checkpoint as ``<run>/<name>.onnx``."""
    model, meta = load_run(run, cfg)
    return export_checked(model, run / f"{cfg.name}.onnx", meta)
