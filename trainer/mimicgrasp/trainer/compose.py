"""Gated composition: trained runs in one ONNX graph, chosen per observation by the object's
size factor lambda (observation field ``scale``) and, optionally, by the hand's size (the
segment lengths that the observation's joint anchors show). docs/TRAINING.md "Composition".

The inner run acts while lambda lies in its band, the outer run everywhere else; with
``--hands``, a third run takes the inner run's place in the band for every hand other than
the standard one. The graph's inputs, outputs and contract are a single policy's, so the
core, the server and the evaluation load it like any other; the metadata names every run.

    mimicgrasp-compose runs/wrap-c runs/chain-3 --band 0.475 1.075 --hands runs/wrap-h \
        --name default --out policies/default.onnx
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import FINGERS
from mimicgrasp.core.observation import SLICES

from .config import config_from_json
from .export import export_checked, load_run
from .model import ActionHead, ActorCritic

SCALE_INDEX = SLICES["scale"].start
JOINT_POS = SLICES["joint_pos"]
# A hand is the standard one while every proximal and middle segment it shows is within this
# fraction of the standard hand's length (hand.py); the distal segments end at the fingertip,
# which the joint anchors do not show, so a hand that differs only there counts as standard.
HAND_TOLERANCE = 0.01


# The gates choose between the runs' normalised actions u (observation normaliser and actor
# of each run); the composed graph then applies the action head once, since every run's head
# is the same function of the observation (compose() checks it). Rows are independent, so
# head(where(c, u1, u2)) is exactly where(c, head(u1), head(u2)).


class Actor(nn.Module):
    """One run's raw observation float32 [B, 199] -> normalised action u [B, 20]."""

    def __init__(self, model: ActorCritic) -> None:
        super().__init__()
        self.norm, self.actor = model.norm, model.actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.norm(obs))


class Headed(nn.Module):
    """What is exported: raw observation -> velocities float32 [B, 20], the head over ``u``."""

    def __init__(self, u: nn.Module, head: ActionHead) -> None:
        super().__init__()
        self.u, self.head = u, head

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(obs, self.u(obs))


class SizeGatedPolicy(nn.Module):
    """raw observation float32 [B, 199] -> u [B, 20]: ``inner``'s where band[0] <= lambda <=
    band[1], ``outer``'s elsewhere (both run; the MLPs cost microseconds against the physics
    step)."""

    def __init__(self, inner: nn.Module, outer: nn.Module, band: tuple[float, float]) -> None:
        super().__init__()
        self.inner, self.outer = inner, outer
        self.lo, self.hi = band

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lam = obs[:, SCALE_INDEX : SCALE_INDEX + 1]
        inside = (lam >= self.lo) & (lam <= self.hi)
        return torch.where(inside, self.inner(obs), self.outer(obs))


class HandGatedPolicy(nn.Module):
    """raw observation float32 [B, 199] -> u [B, 20]: ``standard``'s for the
    standard hand (every proximal and middle segment within HAND_TOLERANCE of its length),
    ``retargeted``'s for any other (both run)."""

    def __init__(self, standard: nn.Module, retargeted: nn.Module) -> None:
        super().__init__()
        self.standard, self.retargeted = standard, retargeted
        hand = HandSpec()
        lengths = torch.tensor([[hand.segment_length(f, s) for s in (0, 1)] for f in FINGERS])
        # Squared bounds, so that the graph compares squared lengths and takes no root.
        self.lo2: torch.Tensor
        self.hi2: torch.Tensor
        self.register_buffer("lo2", ((1.0 - HAND_TOLERANCE) * lengths).square().to(torch.float32))
        self.register_buffer("hi2", ((1.0 + HAND_TOLERANCE) * lengths).square().to(torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        anchors = obs[:, JOINT_POS].reshape(-1, len(FINGERS), 3, 3)  # finger, joint, xyz
        step = anchors[:, :, 1:] - anchors[:, :, :-1]  # proximal, middle segment vectors
        length2 = (step * step).sum(dim=-1)
        outside = torch.maximum(self.lo2 - length2, length2 - self.hi2)  # > 0: off by > tolerance
        standard = outside.flatten(1).amax(dim=1, keepdim=True) <= 0.0
        return torch.where(standard, self.standard(obs), self.retargeted(obs))


def _load(role: str, run: Path) -> tuple[ActorCritic, dict[str, str]]:
    if not (run / "config.json").exists() or not (run / "checkpoint.pt").exists():
        raise FileNotFoundError(f"{role} run {str(run)!r} needs config.json and checkpoint.pt")
    return load_run(run, config_from_json(json.loads((run / "config.json").read_text())))


def _shared_head(models: dict[str, ActorCritic]) -> ActionHead:
    """The one action head of every run; runs whose heads differ (a residual run and a raw one)
    cannot share a graph's head."""
    (first_role, first), *rest = models.items()
    for role, model in rest:
        same = model.head.scale == first.head.scale and torch.equal(
            model.head.ref_velocity, first.head.ref_velocity
        )
        if not same:
            raise ValueError(
                f"the {role} run's action head differs from the {first_role} run's (residual or"
                " reference velocities): compose runs trained with the same head"
            )
    return first.head


def compose(
    inner_run: Path,
    outer_run: Path,
    band: tuple[float, float],
    name: str,
    out: Path,
    hands_run: Path | None = None,
) -> Path:
    """Write ``out``, the composition of finished runs (folders with config.json and
    checkpoint.pt): ``inner_run`` inside the lambda band (for the standard hand only when
    ``hands_run`` is given, which acts there for every other hand), ``outer_run`` outside it.
    Parity-checked like a single run's export."""
    lo, hi = band
    if not 0.0 < lo < hi:
        raise ValueError(f"band must be 0 < lo < hi (lambda), got {band}")
    inner_model, inner_meta = _load("inner", inner_run)
    outer_model, outer_meta = _load("outer", outer_run)
    models = {"inner": inner_model, "outer": outer_model}
    inner: nn.Module = Actor(inner_model)
    components: list[dict[str, Any]] = [{**inner_meta, "scale_band": [lo, hi], "hands": "all"}]
    if hands_run is not None:
        hands_model, hands_meta = _load("hands", hands_run)
        models["hands"] = hands_model
        inner = HandGatedPolicy(inner, Actor(hands_model))
        components = [
            {**inner_meta, "scale_band": [lo, hi], "hands": "standard"},
            {**hands_meta, "scale_band": [lo, hi], "hands": "retargeted"},
        ]
    components.append({**outer_meta, "scale_band": "outside", "hands": "all"})
    policy = Headed(SizeGatedPolicy(inner, Actor(outer_model), (lo, hi)), _shared_head(models))
    settings = sorted({str(m["reward_setting"]) for m in components})
    extra = {
        "name": name,
        "reward_setting": "+".join(settings),
        "training_steps": str(sum(int(m["training_steps"]) for m in components)),
        "training_wall_s": str(sum(int(m["training_wall_s"]) for m in components)),
        "training_machine": inner_meta["training_machine"],
        "code_version": inner_meta["code_version"],
        "torch_version": inner_meta["torch_version"],
        "components": json.dumps(components),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    return export_checked(policy, out, extra)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="mimicgrasp-compose", description=__doc__.split("\n\n")[0])
    ap.add_argument("inner", type=Path, help="run folder whose policy acts inside the band")
    ap.add_argument("outer", type=Path, help="run folder whose policy acts outside it")
    ap.add_argument("--band", type=float, nargs=2, metavar=("LO", "HI"), required=True, help="lambda band")
    ap.add_argument(
        "--hands",
        type=Path,
        metavar="RUN",
        help="run folder whose policy acts inside the band for every hand but the standard one",
    )
    ap.add_argument("--name", required=True, help="the policy's name (metadata)")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    args = ap.parse_args(argv)
    path = compose(args.inner, args.outer, (args.band[0], args.band[1]), args.name, args.out, args.hands)
    print(f"exported {path}")


if __name__ == "__main__":
    main()
