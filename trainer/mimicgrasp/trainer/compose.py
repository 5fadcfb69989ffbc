"""Gated composition: trained runs in one ONNX graph, chosen per observation by the object's
size factor lambda (observation field ``scale``) and, optionally, by the hand's size (the
segment lengths that the observation's joint anchors show). docs/TRAINING.md "Composition".

The inner run acts while lambda lies in its band, the outer run everywhere else; with
``--hands``, another run takes the inner run's place in the band for every hand other than
the standard one, and with ``--above``, another takes the outer run's above the band. The
graph's inputs, outputs and contract are a single policy's, so the
core, the server and the evaluation load it like any other; the metadata names every run.

    mimicgrasp-compose runs/wrap-c runs/chain-3 --band 0.475 1.075 --hands runs/hands-a \
        --above runs/large-a --name default --out policies/default.onnx
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mimicgrasp.core import env
from mimicgrasp.core.hand import HAND_PRESETS, HandSpec
from mimicgrasp.core.joints import FINGERS, N_DOFS
from mimicgrasp.core.objects import SCALE_MAX, SCALE_MIN, ObjectSpec
from mimicgrasp.core.observation import OBS_SIZE, SLICES

from .config import config_from_json
from .export import PARITY_ATOL, export_checked, legacy_export, load_run, parity_error
from .model import ActionHead, ActorCritic

SCALE_INDEX = SLICES["scale"].start
JOINT_POS = SLICES["joint_pos"]
# A hand is the standard one while every proximal and middle segment it shows is within this
# fraction of the standard hand's length (hand.py); the distal segments end at the fingertip,
# which the joint anchors do not show, so a hand that differs only there counts as standard.
HAND_TOLERANCE = 0.01


# The graph chooses between the runs' normalised actions u (each run's observation normaliser
# and actor), then applies the action head once, since every run's head is the same function
# of the observation (compose() checks it); rows are independent, so head(where(c, u1, u2)) is
# exactly where(c, head(u1), head(u2)).


class Actor(nn.Module):
    """One run's raw observation float32 [B, 199] -> normalised action u [B, 20]."""

    def __init__(self, model: ActorCritic) -> None:
        super().__init__()
        self.norm, self.actor = model.norm, model.actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.norm(obs))


class StandardHand(nn.Module):
    """raw observation float32 [B, 199] -> bool [B, 1]: every proximal and middle segment the
    joint anchors show is within HAND_TOLERANCE of the standard hand's length."""

    def __init__(self) -> None:
        super().__init__()
        hand = HandSpec()
        lengths = torch.tensor([[hand.segment_length(f, s) for s in (0, 1)] for f in FINGERS])
        # Squared bounds, so that the graph compares squared lengths and takes no root.
        self.lo2: torch.Tensor
        self.hi2: torch.Tensor
        self.register_buffer("lo2", ((1.0 - HAND_TOLERANCE) * lengths).square().to(torch.float32))
        self.register_buffer("hi2", ((1.0 + HAND_TOLERANCE) * lengths).square().to(torch.float32))
        self.start, self.stop, self.fingers = JOINT_POS.start, JOINT_POS.stop, len(FINGERS)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        anchors = obs[:, self.start : self.stop].reshape(-1, self.fingers, 3, 3)  # finger, joint, xyz
        step = anchors[:, :, 1:] - anchors[:, :, :-1]  # proximal, middle segment vectors
        length2 = (step * step).sum(dim=-1)
        outside = torch.maximum(self.lo2 - length2, length2 - self.hi2)  # > 0: off by > tolerance
        return outside.flatten(1).amax(dim=1, keepdim=True) <= 0.0


class ComposedPolicy(nn.Module):
    """What is exported: raw observation float32 [B, 199] -> velocities float32 [B, 20].

    Inside the lambda band, ``inner``'s actions for the standard hand and ``hands``'s for any
    other (``inner``'s for every hand when there is no hands run); above it, ``above``'s
    (``outer``'s when there is no above run); below it, ``outer``'s.
    When every row of a batch goes to one run, as the one observation of a grasp's control
    step does, only that run's network runs (an ONNX ``If``); a mixed batch runs all of them
    and picks per row. Scripted (torch.jit.script) so that the branches reach the graph."""

    __constants__ = ("has_hands", "has_above")  # resolved when scripted: no run, no branch

    def __init__(
        self,
        inner: ActorCritic,
        outer: ActorCritic,
        band: tuple[float, float],
        head: ActionHead,
        hands: ActorCritic | None = None,
        above: ActorCritic | None = None,
    ) -> None:
        super().__init__()
        example = torch.zeros(2, OBS_SIZE)

        def traced(model: ActorCritic) -> torch.jit.ScriptModule:
            return torch.jit.trace(Actor(model).eval(), example)

        self.inner, self.outer = traced(inner), traced(outer)
        self.hands = traced(hands if hands is not None else inner)
        self.has_hands = hands is not None
        self.above = traced(above if above is not None else outer)
        self.has_above = above is not None
        self.standard_hand = StandardHand()
        self.head = torch.jit.trace(head.eval(), (example, torch.zeros(2, N_DOFS)))
        self.lo, self.hi = float(band[0]), float(band[1])
        self.scale = SCALE_INDEX

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lam = obs[:, self.scale : self.scale + 1]
        inside = (lam >= self.lo) & (lam <= self.hi)
        standard = torch.ones_like(inside)
        if self.has_hands:
            standard = self.standard_hand(obs)
        if bool(inside.all()):
            if bool(standard.all()):
                u = self.inner(obs)
            elif not bool(standard.any()):
                u = self.hands(obs)
            else:
                u = torch.where(standard, self.inner(obs), self.hands(obs))
        elif self.has_above and bool((lam > self.hi).all()):
            u = self.above(obs)
        elif not bool(inside.any()) and not (self.has_above and bool((lam > self.hi).any())):
            u = self.outer(obs)
        else:
            out = self.outer(obs)
            if self.has_above:
                out = torch.where(lam > self.hi, self.above(obs), out)
            u = torch.where(inside, torch.where(standard, self.inner(obs), self.hands(obs)), out)
        return self.head(obs, u)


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
    above_run: Path | None = None,
) -> Path:
    """Write ``out``, the composition of finished runs (folders with config.json and
    checkpoint.pt): ``inner_run`` inside the lambda band (for the standard hand only when
    ``hands_run`` is given, which acts there for every other hand), ``outer_run`` outside it
    (below it only when ``above_run`` is given, which acts above it). Parity-checked like a
    single run's export."""
    lo, hi = band
    if not 0.0 < lo < hi:
        raise ValueError(f"band must be 0 < lo < hi (lambda), got {band}")
    inner_model, inner_meta = _load("inner", inner_run)
    outer_model, outer_meta = _load("outer", outer_run)
    models = {"inner": inner_model, "outer": outer_model}
    hands_model = None
    components: list[dict[str, Any]] = [{**inner_meta, "scale_band": [lo, hi], "hands": "all"}]
    if hands_run is not None:
        hands_model, hands_meta = _load("hands", hands_run)
        models["hands"] = hands_model
        components = [
            {**inner_meta, "scale_band": [lo, hi], "hands": "standard"},
            {**hands_meta, "scale_band": [lo, hi], "hands": "retargeted"},
        ]
    above_model = None
    if above_run is not None:
        above_model, above_meta = _load("above", above_run)
        models["above"] = above_model
        components += [
            {**outer_meta, "scale_band": "below", "hands": "all"},
            {**above_meta, "scale_band": "above", "hands": "all"},
        ]
    else:
        components.append({**outer_meta, "scale_band": "outside", "hands": "all"})
    head = _shared_head(models)
    with legacy_export():  # torch.jit (trace inside, script here) is deprecated; export.py
        policy = torch.jit.script(
            ComposedPolicy(inner_model, outer_model, (lo, hi), head, hands_model, above_model)
        )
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
    export_checked(policy, out, extra)  # random observations: mixed batches, every run at once
    _check_branches(policy, out, (lo, hi))
    return out


def _check_branches(policy: nn.Module, path: Path, band: tuple[float, float]) -> None:
    """Parity of each branch that a single observation takes (a grasp's control step): a
    standard and a short hand inside the band, the standard and the long hand on either side
    of it."""
    lo, hi = band
    rng = np.random.default_rng(0)
    mid = (lo + hi) / 2
    cases = [("normal", mid), ("short", mid)] + [
        (h, x) for h in ("normal", "long") for x in (lo - 0.05, hi + 0.05)
    ]
    for hand, scale in [(h, round(x, 3)) for h, x in cases if SCALE_MIN <= x <= SCALE_MAX]:
        _, obs = env.reset(rng, ObjectSpec("cube", scale), HAND_PRESETS[hand])
        err = parity_error(policy, path, obs.astype(np.float32)[None])
        if err > PARITY_ATOL:
            path.unlink()
            raise RuntimeError(
                f"torch-vs-onnxruntime parity failed on the {hand} hand at lambda {scale:.3f}: "
                f"max error {err:.2e} > {PARITY_ATOL}"
            )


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
    ap.add_argument(
        "--above",
        type=Path,
        metavar="RUN",
        help="run folder whose policy acts above the band, for every hand (the outer run then acts below it)",
    )
    ap.add_argument("--name", required=True, help="the policy's name (metadata)")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    args = ap.parse_args(argv)
    path = compose(
        args.inner, args.outer, (args.band[0], args.band[1]), args.name, args.out, args.hands, args.above
    )
    print(f"exported {path}")


if __name__ == "__main__":
    main()
