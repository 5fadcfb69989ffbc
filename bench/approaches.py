"""Approaches with a policy (docs/DESIGN.md "Approaches"): hold success, Sim and penetration
for top, side and auto with K = 1 and K = 4 on the issue's sized grid, a few seeds each; and
the time of K = 4 candidates on 2 threads against one rollout (K = 1).

Each object is built through the wire model; the approaches are the server's
(service.approaches), K candidates run as rollout_many runs them and the best is chosen as
the server chooses it (rollout.best_candidate). "-" where the planner has no approach of
that kind (a side approach that would put the hand into the table).

Run: .venv/bin/python bench/approaches.py [--policy policies/default.onnx] [--seeds 3]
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
from mimicgrasp.core.errors import InvalidInputError
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import RolloutJob, RolloutResult, best_candidate, rollout_many
from mimicgrasp.server.service import approaches, object_spec

ROOT = Path(__file__).resolve().parents[1]
S2 = math.sqrt(0.5)

GRID: dict[str, dict[str, Any]] = {
    "box 5x5x12 standing": {"shape": "box", "size": [0.05, 0.05, 0.12]},
    "box 12x7x4 flat": {"shape": "box", "size": [0.12, 0.07, 0.04]},
    "cylinder r3.3 h12 standing": {"shape": "cylinder", "radius": 0.033, "height": 0.12},
    "cylinder r2 h18 lying": {
        "shape": "cylinder",
        "radius": 0.02,
        "height": 0.18,
        "orientation": [S2, 0.0, 0.0, S2],
    },
    "capsule r2 h11 standing": {"shape": "capsule", "radius": 0.02, "height": 0.11},
    "capsule r2 h11 lying, yaw 0.6": {
        "shape": "capsule",
        "radius": 0.02,
        "height": 0.11,
        "orientation": [S2, 0.0, 0.0, S2],
        "yaw": 0.6,
    },
    "ellipsoid 9x6x5": {"shape": "ellipsoid", "size": [0.09, 0.06, 0.05]},
    "sphere r3": {"shape": "sphere", "radius": 0.03},
}
MODES = (("top", 1), ("side", 1), ("auto", 1), ("auto", 4))


def _request(obj: dict[str, Any], kind: str, k: int, seed: int) -> wire.GraspRequest:
    return wire.GraspRequest.model_validate({"object": obj, "approach": kind, "candidates": k, "seed": seed})


def _best(policy: OnnxPolicy, req: wire.GraspRequest, threads: int) -> RolloutResult | None:
    try:
        found = approaches(req)
    except InvalidInputError:  # no approach of this kind reaches the object
        return None
    obj, hand = object_spec(req.object), HandSpec()
    jobs = [RolloutJob(obj, hand, seed=req.seed, reward=False, approach=a) for a in found]
    results = rollout_many(lambda: policy, jobs, threads)
    return results[best_candidate(results)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", type=Path, default=ROOT / "policies" / "default.onnx")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--timing-only", action="store_true", help="only the K = 4 against K = 1 times")
    args = ap.parse_args()
    policy = OnnxPolicy(args.policy)
    print(
        f"policy {policy.info.name} {policy.info.sha256[:12]}; mujoco {mujoco.__version__}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus; seeds 0..{args.seeds - 1}"
    )
    print(
        "hold = held episodes / seeds; Sim, penetration (mm): means; approach: the chosen one's kind (auto)"
    )
    head = f"{'object':30s}" + "".join(f" | {kind + ' K=' + str(k):>22s}" for kind, k in MODES)
    print(head)
    print("-" * len(head))
    for name, obj in GRID.items() if not args.timing_only else ():
        cells = []
        for kind, k in MODES:
            runs = [_best(policy, _request(obj, kind, k, s), args.threads) for s in range(args.seeds)]
            if any(r is None for r in runs):
                cells.append(f"{'-':>22s}")
                continue
            done = [r for r in runs if r is not None]
            hold = sum(r.metrics.hold_success for r in done)
            sim = float(np.mean([r.metrics.sim for r in done]))
            pen = float(np.mean([r.metrics.max_penetration_mm for r in done]))
            kinds = "".join(sorted({r.approach.kind[0] for r in done if r.approach is not None}))
            cells.append(f"{hold}/{len(done)} {sim:5.3f} {pen:4.1f}mm {kinds:>3s}")
        print(f"{name:30s}" + "".join(f" | {c:>22s}" for c in cells))
    # The time of K = 4 on the threads against K = 1, on the standing can and box: best of 5
    # repeats each, wall clock and this process's CPU time (the load average says how
    # much of the machine other processes took meanwhile).
    print()
    for name in ("cylinder r3.3 h12 standing", "box 5x5x12 standing"):
        req1, req4 = _request(GRID[name], "auto", 1, 0), _request(GRID[name], "auto", 4, 0)
        n4 = len(approaches(req4))

        def clock(req: wire.GraspRequest, threads: int) -> tuple[float, float]:
            wall, cpu = math.inf, math.inf
            for _ in range(5):
                t, c = time.perf_counter(), time.process_time()
                _best(policy, req, threads)
                wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
            return wall, cpu

        (w1, c1), (w4, c4) = clock(req1, 1), clock(req4, args.threads)
        print(
            f"{name}: K=1 {w1 * 1000:.0f} ms ({c1 * 1000:.0f} ms CPU); K=4 ({n4} distinct candidates) on "
            f"{args.threads} threads {w4 * 1000:.0f} ms ({c4 * 1000:.0f} ms CPU); wall ratio {w4 / w1:.2f}, "
            f"CPU ratio {c4 / c1:.2f}; load average {os.getloadavg()[0]:.1f}"
        )


if __name__ == "__main__":
    main()
