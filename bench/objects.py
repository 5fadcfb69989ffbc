"""A policy on every object form (docs/DESIGN.md "Object model"): hold success, Sim, eta
and penetration per form, a few episodes each (seeds 0..n-1), with the paper's forms beside
them for reference. Each object is built through the wire model, as a request would be.

Run: .venv/bin/python bench/objects.py [--policy policies/default.onnx] [--episodes 3]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mimicgrasp import wire
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import rollout
from mimicgrasp.server.service import object_spec

ROOT = Path(__file__).resolve().parents[1]
S2 = math.sqrt(0.5)

# The sized grid, a few more, and the paper's forms for reference.
FORMS: dict[str, dict[str, Any]] = {
    "box 5x5x12 cm (standing)": {"shape": "box", "size": [0.05, 0.05, 0.12]},
    "box 12x7x4 cm (flat)": {"shape": "box", "size": [0.12, 0.07, 0.04]},
    "cylinder r 3.3 h 12 cm standing": {"shape": "cylinder", "radius": 0.033, "height": 0.12},
    "cylinder r 2 h 18 cm lying (90 deg about x)": {
        "shape": "cylinder",
        "radius": 0.02,
        "height": 0.18,
        "orientation": [S2, 0.0, 0.0, S2],
    },
    "capsule r 2 h 11 cm (standing)": {"shape": "capsule", "radius": 0.02, "height": 0.11},
    "ellipsoid 9x6x5 cm": {"shape": "ellipsoid", "size": [0.09, 0.06, 0.05]},
    "sphere r 3 cm": {"shape": "sphere", "radius": 0.03},
    "box 6 cm cube": {"shape": "box", "size": [0.06, 0.06, 0.06]},
    "cylinder r 3.5 h 20 cm lying across the palm (90 deg about y)": {
        "shape": "cylinder",
        "radius": 0.035,
        "height": 0.20,
        "orientation": [0.0, S2, 0.0, S2],
    },
    "capsule r 2 h 11 cm lying across the palm": {
        "shape": "capsule",
        "radius": 0.02,
        "height": 0.11,
        "orientation": [0.0, S2, 0.0, S2],
    },
    "paper sphere lambda 0.75": {"shape": "sphere", "scale": 0.75},
    "paper cube lambda 0.75": {"shape": "cube", "scale": 0.75},
    "paper cylinder lambda 0.75": {"shape": "cylinder", "scale": 0.75},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default=str(ROOT / "policies" / "default.onnx"))
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()
    policy = OnnxPolicy(args.policy)
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} cores, mujoco {mujoco.__version__}")
    print(f"policy: {policy.info.name} {policy.info.version} sha256 {policy.info.sha256[:12]}")
    print(f"{args.episodes} episodes a form (seeds 0..{args.episodes - 1}); penetration: the worst episode")
    print("| object | D cm | lambda seen | hold success | Sim | eta | max penetration mm |")
    print("|---|---|---|---|---|---|---|")
    start = time.perf_counter()
    for name, body in FORMS.items():
        obj = object_spec(wire.ObjectRequest.model_validate(body))
        ms = [rollout(policy, obj, seed=s, reward=False).metrics for s in range(args.episodes)]
        hold = np.mean([m.hold_success for m in ms])
        sim = np.mean([m.sim for m in ms])
        eta = np.mean([m.eta for m in ms])
        pen = np.max([m.max_penetration_mm for m in ms])
        print(
            f"| {name} | {obj.size * 100:.1f} | {obj.size_factor:.2f} | {hold:.0%} | {sim:.1%} | "
            f"{eta:.1%} | {pen:.1f} |"
        )
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
