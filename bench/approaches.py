"""Approaches with a policy (docs/DESIGN.md "Approaches"): hold success, Sim and penetration
for top, side and auto (the planner's best alone, the physics check in turn up to the
default bound, K = 4 at once) on the issue's sized grid, a few seeds each; the same for
objects drawn from the general task's training distribution (sized primitives and procedural
meshes, a fixed draw: not the evaluation's objects), with the answers held within the check's
penetration limit and the rollouts each answer took, and with ``--procedural N`` the same
for N procedural meshes alone (another fixed draw); and the time of K = 4 candidates on 2
threads against one rollout (K = 1).

Each object is built through the wire model; the approaches are the server's
(service.approaches), and a request is answered as the server answers it: its first K
candidates at once (in threads), then the next approaches in turn while none holds clean, up
to ``attempts`` (rollout.until_held), the best chosen by rollout.best_candidate; a candidate
whose physics broke is passed over, as the server passes it over.
"-" where the planner has no approach of that kind (a side approach that would put the hand
into the table).

Run: .venv/bin/python bench/approaches.py [--policy policies/default.onnx] [--seeds 3] [--sample 44]
     [--procedural 40]
"""

from __future__ import annotations

import mimicgrasp.core  # noqa: F401  (first: its one BLAS thread is set before numpy loads)

# isort: split
import argparse
import math
import os
import platform
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mimicgrasp import wire
from mimicgrasp.core.approach import ATTEMPTS_DEFAULT, Approach
from mimicgrasp.core.errors import InvalidInputError
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import (
    BROKEN,
    CLEAN_PENETRATION_MM,
    RolloutResult,
    best_candidate,
    held_clean,
    rollout,
    until_held,
)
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
# (approach, candidates, attempts)
MODES = (
    ("top", 1, 1),
    ("side", 1, 1),
    ("auto", 1, 1),
    ("auto", 1, ATTEMPTS_DEFAULT),
    ("auto", 4, ATTEMPTS_DEFAULT),
)
# The sample tables' modes, with the physics check's penetration limit (mm): the server's
# (rollout.CLEAN_PENETRATION_MM), or any hold at all (inf: the check before the limit); and
# the check's earlier bound of 4 rollouts beside the default.
SAMPLE_MODES = (
    ("auto", 1, 1, CLEAN_PENETRATION_MM),
    ("auto", 1, 4, CLEAN_PENETRATION_MM),
    ("auto", 1, ATTEMPTS_DEFAULT, math.inf),
    ("auto", 1, ATTEMPTS_DEFAULT, CLEAN_PENETRATION_MM),
    ("auto", 4, ATTEMPTS_DEFAULT, CLEAN_PENETRATION_MM),
)
SAMPLE_SEED = 4242  # the draw of training-distribution objects (vecenv.sample_sized, sample_procedural)
PROCEDURAL_SEED = 777  # the draw of procedural meshes alone (--procedural)


def _label(kind: str, k: int, attempts: int, limit_mm: float = CLEAN_PENETRATION_MM) -> str:
    label = f"{kind} K={k}" + (f" <={attempts}" if attempts > k else "")
    return label + (" any" if limit_mm == math.inf else "")


def _request(obj: dict[str, Any], kind: str, k: int, seed: int, attempts: int = 1) -> wire.GraspRequest:
    return wire.GraspRequest.model_validate(
        {"object": obj, "approach": kind, "candidates": k, "attempts": attempts, "seed": seed}
    )


def _answer(
    policy: OnnxPolicy, req: wire.GraspRequest, threads: int, limit_mm: float = CLEAN_PENETRATION_MM
) -> tuple[RolloutResult, int] | None:
    """The server's answer to ``req`` (routes._rollouts) and the rollouts it took, those whose
    physics broke (passed over, as the server passes them) included; ``limit_mm`` the check's
    penetration limit (rollout.held_clean)."""
    try:
        found = approaches(req)
    except InvalidInputError:  # no approach of this kind reaches the object
        return None
    obj, hand = object_spec(req.object), HandSpec()
    ran = [0]

    def one(a: Approach) -> RolloutResult:
        return rollout(policy, obj, hand, seed=req.seed, reward=False, approach=a)

    def at_once(a: Approach) -> RolloutResult | BaseException:
        try:
            return one(a)
        except BROKEN as exc:  # passed over by until_held, as the server's gather passes it
            return exc

    def in_turn(a: Approach) -> RolloutResult:
        ran[0] += 1
        return one(a)

    firsts = found[: req.candidates]
    with ThreadPoolExecutor(max(1, min(threads, len(firsts)))) as pool:
        first = list(pool.map(at_once, firsts))
    results = until_held(in_turn, found[req.candidates : req.attempts], first, limit_mm)
    return results[best_candidate(results, limit_mm)], len(firsts) + ran[0]


def _best(policy: OnnxPolicy, req: wire.GraspRequest, threads: int) -> RolloutResult | None:
    out = _answer(policy, req, threads)
    return None if out is None else out[0]


def _sample(n: int) -> list[ObjectSpec]:
    """``n`` objects of the general task's training distribution: two in three sized
    primitives (upright or lying, any yaw), the rest procedural meshes."""
    from mimicgrasp.trainer.config import GENERAL_TASK
    from mimicgrasp.trainer.vecenv import sample_procedural, sample_sized

    rng = np.random.default_rng(SAMPLE_SEED)
    sized = [sample_sized(rng, GENERAL_TASK, (0.0, 0.0)) for _ in range(n - n // 3)]
    return sized + [sample_procedural(rng, GENERAL_TASK, (0.0, 0.0)) for _ in range(n // 3)]


def _procedural(n: int) -> list[ObjectSpec]:
    """``n`` procedural meshes of the general task (hulls, superquadrics, compounds)."""
    from mimicgrasp.trainer.config import GENERAL_TASK
    from mimicgrasp.trainer.vecenv import sample_procedural

    rng = np.random.default_rng(PROCEDURAL_SEED)
    return [sample_procedural(rng, GENERAL_TASK, (0.0, 0.0)) for _ in range(n)]


def _sample_table(policy: OnnxPolicy, objs: list[ObjectSpec], title: str, seeds: int, threads: int) -> None:
    """Hold success over ``objs`` by mode, the answers held clean (within the check's
    penetration limit) and those deeper than it, the deepest, and the rollouts an answer took
    on average."""
    print(f"\n{len(objs)} {title}, seeds 0..{seeds - 1}:")
    for kind, k, attempts, limit in SAMPLE_MODES:
        held = clean = deep = ran = total = 0
        worst = 0.0
        for obj in objs:
            for s in range(seeds):
                req = _request(_wire_object(obj), kind, k, s, attempts)
                out = _answer(policy, req, threads, limit)
                if out is None:
                    continue
                m = out[0].metrics
                held += m.hold_success
                clean += held_clean(m)
                deep += m.max_penetration_mm > CLEAN_PENETRATION_MM
                worst = max(worst, m.max_penetration_mm)
                ran += out[1]
                total += 1
        print(
            f"  {_label(kind, k, attempts, limit):16s} hold {held}/{total} = {held / total:.0%};"
            f" held within {CLEAN_PENETRATION_MM:g} mm {clean}; deeper than {CLEAN_PENETRATION_MM:g} mm"
            f" {deep}, deepest {worst:.1f} mm; rollouts per answer {ran / total:.2f}"
        )


def _wire_object(obj: ObjectSpec) -> dict[str, Any]:
    """The wire form of a sampled object (its mesh registered in this process's registry)."""
    out: dict[str, Any] = {"mesh": obj.mesh} if obj.shape == "mesh" else {"shape": obj.shape}
    out["yaw"] = obj.yaw
    if obj.size_xyz is not None:
        out["size"] = list(obj.size_xyz)
    if obj.radius is not None:
        out["radius"] = obj.radius
    if obj.height is not None:
        out["height"] = obj.height
    if obj.orientation is not None:
        out["orientation"] = list(obj.orientation)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", type=Path, default=ROOT / "policies" / "default.onnx")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sample", type=int, default=44, help="training-distribution objects (0: none)")
    ap.add_argument("--procedural", type=int, default=0, help="procedural meshes alone (0: none)")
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
    head = f"{'object':30s}" + "".join(f" | {_label(*m):>22s}" for m in MODES)
    print(head)
    print("-" * len(head))
    for name, obj in GRID.items() if not args.timing_only else ():
        cells = []
        for kind, k, attempts in MODES:
            runs = [
                _best(policy, _request(obj, kind, k, s, attempts), args.threads) for s in range(args.seeds)
            ]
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
    if args.sample and not args.timing_only:
        title = f"objects of the training distribution (draw {SAMPLE_SEED})"
        _sample_table(policy, _sample(args.sample), title, args.seeds, args.threads)
    if args.procedural and not args.timing_only:
        title = f"procedural meshes of the training distribution (draw {PROCEDURAL_SEED})"
        _sample_table(policy, _procedural(args.procedural), title, args.seeds, args.threads)
    # The time of K = 4 on the threads against K = 1, on the standing can and box: best of 5
    # repeats each, wall clock and this process's CPU time (the load average says how
    # much of the machine other processes took meanwhile).
    print()
    for name in ("cylinder r3.3 h12 standing", "box 5x5x12 standing"):
        req1, req4 = _request(GRID[name], "auto", 1, 0), _request(GRID[name], "auto", 4, 0, 4)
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
