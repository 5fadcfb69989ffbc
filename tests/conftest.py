"""Shared fixtures: the test grid (every primitive x the paper's scales x the paper's hands),
a folder with a real exported policy, and the Prometheus reader."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from mimicgrasp.core import env, scene
from mimicgrasp.core.baselines import CurlUntilContactPolicy, ReplayPolicy
from mimicgrasp.core.hand import HAND_PRESETS, HandSpec
from mimicgrasp.core.objects import SHAPES, ObjectSpec
from mimicgrasp.core.rollout import RolloutResult, rollout

SCALES = (0.3, 0.5, 0.75, 1.0, 1.2)
HANDS = tuple(HAND_PRESETS)  # normal 1.0, short 0.7, long 1.3, mixed
GRID = [(s, lam, h) for s in SHAPES for lam in SCALES for h in HANDS]
GRID_IDS = [f"{s}-{lam}-{h}" for s, lam, h in GRID]


@functools.cache
def baseline_rollout(policy: str, shape: str, scale: float, hand: str, seed: int = 0) -> RolloutResult:
    """One rollout per grid cell and baseline, shared by the tests of a worker."""
    pol = ReplayPolicy() if policy == "replay" else CurlUntilContactPolicy()
    return rollout(pol, ObjectSpec(shape, scale), HAND_PRESETS[hand], seed=seed)


@pytest.fixture(params=GRID, ids=GRID_IDS)
def cell(request: pytest.FixtureRequest) -> tuple[str, float, str]:
    return request.param  # type: ignore[no-any-return]


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real exported policy: zero corrections, i.e. the reference replayed closed-loop; and
    a file that is not one (the server refuses it and serves the other)."""
    import torch

    from mimicgrasp.trainer.config import PRESETS
    from mimicgrasp.trainer.export import export_onnx
    from mimicgrasp.trainer.train import build_model

    folder = tmp_path_factory.mktemp("policies")
    model = build_model(PRESETS["smoke"][1])
    with torch.no_grad():
        for p in model.actor.parameters():
            p.zero_()
    export_onnx(model, folder / "default.onnx", {"name": "default", "version": "test"})
    (folder / "default.md").write_text("# card\n")
    (folder / "broken.onnx").write_bytes(b"junk")
    return folder


def hand_of(name: str) -> HandSpec:
    return HAND_PRESETS[name]


def metric_value(text: str, name: str) -> float:
    """One unlabelled sample from a Prometheus exposition (the body of GET /metrics)."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"{name} not in /metrics")


# A stack arena this small runs out inside the constraint solver once the fingers touch a
# lambda 0.75 ball (MuJoCo's fatal error "mj_stackAlloc: out of memory", near step 75; sparse
# constraint Jacobians need less than dense ones did).
SMALL_ARENA_BYTES = 13_000


def starve_arena(monkeypatch: pytest.MonkeyPatch, obj: ObjectSpec, hand: HandSpec | None = None) -> None:
    """Make env.reset build ``obj`` (with ``hand``, today's approach) with that small arena;
    others as usual."""
    hand = hand or HandSpec()
    spec = scene.build_spec(hand, obj)
    spec.memory = SMALL_ARENA_BYTES
    small = scene._index(hand, obj, spec.compile())
    real = env.build_scene
    monkeypatch.setattr(
        env, "build_scene", lambda h, o, *a: small if (h, o, *a) == (hand, obj) else real(h, o, *a)
    )
