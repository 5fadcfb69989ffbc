"""Size-gated composition: two trained runs in one ONNX graph, chosen per observation by the
object's size factor lambda (observation field ``scale``). docs/TRAINING.md "Composition".

The inner run acts while lambda lies in its band, the outer run everywhere else. The graph's
inputs, outputs and contract are a single policy's, so the core, the server and the
evaluation load it like any other; the metadata names both runs.

    mimicgrasp-compose runs/wrap-c runs/chain-3 --band 0.475 1.075 --name default --out policies/default.onnx
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mimicgrasp.core.observation import SLICES

from .config import config_from_json
from .export import export_checked, load_run
from .model import DeterministicPolicy

SCALE_INDEX = SLICES["scale"].start


class SizeGatedPolicy(nn.Module):
    """raw observation float32 [B, 199] -> velocities float32 [B, 20]: ``inner``'s where
    band[0] <= lambda <= band[1], ``outer``'s elsewhere (both run; the MLPs cost microseconds
    against the physics step)."""

    def __init__(self, inner: nn.Module, outer: nn.Module, band: tuple[float, float]) -> None:
        super().__init__()
        self.inner, self.outer = inner, outer
        self.lo, self.hi = band

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lam = obs[:, SCALE_INDEX : SCALE_INDEX + 1]
        inside = (lam >= self.lo) & (lam <= self.hi)
        return torch.where(inside, self.inner(obs), self.outer(obs))


def compose(inner_run: Path, outer_run: Path, band: tuple[float, float], name: str, out: Path) -> Path:
    """Write ``out``, the composition of two finished runs (folders with config.json and
    checkpoint.pt); parity-checked like a single run's export."""
    lo, hi = band
    if not 0.0 < lo < hi:
        raise ValueError(f"band must be 0 < lo < hi (lambda), got {band}")
    loaded: list[tuple[nn.Module, dict[str, str]]] = []
    for role, run in (("inner", inner_run), ("outer", outer_run)):
        if not (run / "config.json").exists() or not (run / "checkpoint.pt").exists():
            raise FileNotFoundError(f"{role} run {str(run)!r} needs config.json and checkpoint.pt")
        cfg = config_from_json(json.loads((run / "config.json").read_text()))
        model, meta = load_run(run, cfg)
        loaded.append((DeterministicPolicy(model), meta))
    (inner, inner_meta), (outer, outer_meta) = loaded
    policy = SizeGatedPolicy(inner, outer, (lo, hi))
    components: list[dict[str, Any]] = [
        {**inner_meta, "scale_band": [lo, hi]},
        {**outer_meta, "scale_band": "outside"},
    ]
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
    ap.add_argument("--name", required=True, help="the policy's name (metadata)")
    ap.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    args = ap.parse_args(argv)
    path = compose(args.inner, args.outer, (args.band[0], args.band[1]), args.name, args.out)
    print(f"exported {path}")


if __name__ == "__main__":
    main()
