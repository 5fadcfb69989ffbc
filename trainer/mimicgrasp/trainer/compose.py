"""Gated composition: trained runs in one ONNX graph, chosen per observation by the object's
size factor lambda (observation field ``scale``) and, optionally, by the hand's size (the
segment lengths that the observation's joint anchors show). docs/TRAINING.md "Composition".

The inner run acts while lambda lies in its band, the outer run everywhere else. Three
options take parts of that: ``--hands``, the band for every hand other than the standard
one; ``--above``, above the band; ``--above-hands``, above the band for every hand other
than the standard one. The graph's inputs, outputs and contract are a single policy's, so
the core, the server and the evaluation load it like any other; the metadata names every
run.

    mimicgrasp-compose runs/ours-wrap runs/small-2 --band 0.475 1.075 --hands runs/hands \
        --above runs/large --above-hands runs/sizes-grip --name default --out policies/default.onnx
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

from .config import config_from_json, settings_name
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


# lambda's regions (below, inside and above the band) by the hand (the standard one, any
# other): the slots that compose() fills, each with one run.
REGIONS = ("below", "band", "above")
HAND_KINDS = ("standard", "retargeted")
MAX_RUNS = len(REGIONS) * len(HAND_KINDS)  # one run a slot at most


class ComposedPolicy(nn.Module):
    """What is exported: raw observation float32 [B, 199] -> velocities float32 [B, 20].

    ``runs`` are the distinct runs; ``slots[r][h]`` is the index in ``runs`` of the run that
    acts in region r of REGIONS for hand kind h of HAND_KINDS. When every row of a batch goes
    to one run, as the one observation of a grasp's control step does, only that run's
    network runs: nested ONNX ``If`` nodes, so that run i costs i + 1 tests (the band's
    standard-hand run is run 0). A mixed batch runs all of them and picks per row. The hand
    gate runs only when some region's two hands differ. Scripted (torch.jit.script) so that
    the branches reach the graph; the runs are attributes r0-r5, None where there are fewer,
    which scripting drops with their branches."""

    __constants__ = ("gated",)  # resolved when scripted: no hand difference, no hand gate

    def __init__(
        self, runs: list[ActorCritic], slots: list[list[int]], band: tuple[float, float], head: ActionHead
    ) -> None:
        super().__init__()
        if not 1 <= len(runs) <= MAX_RUNS:
            raise ValueError(f"a composition has 1 to {MAX_RUNS} runs, got {len(runs)}")
        example = torch.zeros(2, OBS_SIZE)
        traced = [torch.jit.trace(Actor(m).eval(), example) for m in runs]
        traced += [None] * (MAX_RUNS - len(runs))
        self.r0, self.r1, self.r2, self.r3, self.r4, self.r5 = traced
        self.slot: torch.Tensor  # int64 [6]: region * 2 + (hand is not the standard one)
        self.register_buffer("slot", torch.tensor([i for region in slots for i in region], dtype=torch.int64))
        self.gated = any(std != other for std, other in slots)
        self.standard_hand = StandardHand()
        self.head = torch.jit.trace(head.eval(), (example, torch.zeros(2, N_DOFS)))
        self.lo, self.hi = float(band[0]), float(band[1])
        self.scale = SCALE_INDEX

    def _one(self, obs: torch.Tensor, i: int) -> torch.Tensor:
        """Run i's normalised action, the others untouched (each early return nests the next
        test in the previous one's else branch)."""
        if i == 0:
            return self.r0(obs)
        if self.r1 is not None:  # noqa: SIM102 (scripting drops a None run by this test alone)
            if i == 1:
                return self.r1(obs)
        if self.r2 is not None:  # noqa: SIM102 (scripting drops a None run by this test alone)
            if i == 2:
                return self.r2(obs)
        if self.r3 is not None:  # noqa: SIM102 (scripting drops a None run by this test alone)
            if i == 3:
                return self.r3(obs)
        if self.r4 is not None:  # noqa: SIM102 (scripting drops a None run by this test alone)
            if i == 4:
                return self.r4(obs)
        if self.r5 is not None:  # noqa: SIM102 (scripting drops a None run by this test alone)
            if i == 5:
                return self.r5(obs)
        return self.r0(obs)  # not reached: the slot table holds run indices only

    def _each(self, obs: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Row by row, the normalised action of the run k names ([B, 1] run indices)."""
        u = self.r0(obs)
        if self.r1 is not None:
            u = torch.where(k == 1, self.r1(obs), u)
        if self.r2 is not None:
            u = torch.where(k == 2, self.r2(obs), u)
        if self.r3 is not None:
            u = torch.where(k == 3, self.r3(obs), u)
        if self.r4 is not None:
            u = torch.where(k == 4, self.r4(obs), u)
        if self.r5 is not None:
            u = torch.where(k == 5, self.r5(obs), u)
        return u

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lam = obs[:, self.scale]
        region = (lam >= self.lo).long() + (lam > self.hi).long()  # 0 below, 1 inside, 2 above
        other = torch.zeros_like(region)
        if self.gated:
            other = (~self.standard_hand(obs)[:, 0]).long()
        k = torch.index_select(self.slot, 0, 2 * region + other).unsqueeze(1)  # [B, 1]
        if obs.shape[0] > 0 and bool((k == k[:1]).all()):
            u = self._one(obs, int(k[0, 0]))
        else:
            u = self._each(obs, k)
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


def _scopes(slots: list[list[int]], run: int, band: list[float]) -> list[tuple[Any, str]]:
    """The (``scale_band``, ``hands``) metadata of the slots that run index ``run`` fills:
    regions with the same hands together where a word names them, else one by one."""
    words: dict[tuple[str, ...], Any] = {
        ("band",): band,
        ("below",): "below",
        ("above",): "above",
        ("below", "above"): "outside",
        REGIONS: "all",
    }
    groups: dict[str, list[str]] = {}  # hands -> the regions where the run acts for them
    for region, pair in zip(REGIONS, slots, strict=True):
        hands = [h for h, i in zip(HAND_KINDS, pair, strict=True) if i == run]
        if hands:
            groups.setdefault(hands[0] if len(hands) == 1 else "all", []).append(region)
    scopes = []
    for kind, regions in groups.items():
        key = tuple(regions)
        scopes += [(words[key], kind)] if key in words else [(words[(r,)], kind) for r in regions]
    return scopes


def compose(
    inner_run: Path,
    outer_run: Path,
    band: tuple[float, float],
    name: str,
    out: Path,
    hands_run: Path | None = None,
    above_run: Path | None = None,
    above_hands_run: Path | None = None,
) -> Path:
    """Write ``out``, the composition of finished runs (folders with config.json and
    checkpoint.pt): ``inner_run`` inside the lambda band and ``outer_run`` outside it;
    ``hands_run`` takes the inner run's place for every hand but the standard one,
    ``above_run`` the outer run's above the band (for every hand), and ``above_hands_run``
    the place above the band of every hand but the standard one. Parity-checked like a
    single run's export."""
    lo, hi = band
    if not 0.0 < lo < hi:
        raise ValueError(f"band must be 0 < lo < hi (lambda), got {band}")
    inner, outer = ("inner", inner_run), ("outer", outer_run)
    above = ("above", above_run) if above_run else outer
    chosen = {  # (region, hand kind) -> (role, run folder); the band's first
        ("band", "standard"): inner,
        ("band", "retargeted"): ("hands", hands_run) if hands_run else inner,
        ("below", "standard"): outer,
        ("below", "retargeted"): outer,
        ("above", "standard"): above,
        ("above", "retargeted"): ("above hands", above_hands_run) if above_hands_run else above,
    }
    # Each run folder is loaded once, under the first role (in slot order) that names it,
    # however many slots it fills: one network in the graph, its steps counted once.
    first: dict[Path, tuple[str, Path]] = {}
    for role, run in chosen.values():
        first.setdefault(run.resolve(), (role, run))
    roles = list(first.values())
    index = {key: i for i, key in enumerate(first)}
    loaded = [_load(role, run) for role, run in roles]
    models = {role: model for (role, _), (model, _) in zip(roles, loaded, strict=True)}
    head = _shared_head(models)
    slots = [[index[chosen[(r, h)][1].resolve()] for h in HAND_KINDS] for r in REGIONS]
    components = [
        {**meta, "scale_band": band_word, "hands": hands}
        for i, (_, meta) in enumerate(loaded)
        for band_word, hands in _scopes(slots, i, [lo, hi])
    ]
    with legacy_export():  # torch.jit (trace inside, script here) is deprecated; export.py
        policy = torch.jit.script(ComposedPolicy([m for m, _ in loaded], slots, (lo, hi), head))
    extra = {
        "name": name,
        "reward_setting": settings_name(str(m["reward_setting"]) for m in components),
        "training_steps": str(sum(int(meta["training_steps"]) for _, meta in loaded)),
        "training_wall_s": str(sum(int(meta["training_wall_s"]) for _, meta in loaded)),
        "training_machine": loaded[0][1]["training_machine"],
        "code_version": loaded[0][1]["code_version"],
        "torch_version": loaded[0][1]["torch_version"],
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
    ap.add_argument(
        "--above-hands",
        type=Path,
        metavar="RUN",
        help="run folder whose policy acts above the band for every hand but the standard one",
    )
    ap.add_argument("--name", required=True, help="the policy's name (metadata)")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    args = ap.parse_args(argv)
    band = (args.band[0], args.band[1])
    path = compose(
        args.inner, args.outer, band, args.name, args.out, args.hands, args.above, args.above_hands
    )
    print(f"exported {path}")


if __name__ == "__main__":
    main()
