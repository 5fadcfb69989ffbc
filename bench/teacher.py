"""The default beside the teacher it was distilled from, on what the teacher was never
trained on: the report's sized objects and the held-out meshes, from above and by the
planner's approach (mimicgrasp-eval's cells, 10 episodes each unless told).

Run: .venv/bin/python bench/teacher.py [--episodes 10] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import numpy as np

from mimicgrasp.trainer.config import teacher_path
from mimicgrasp.trainer.evaluate import OBJECTS, CellResult, mesh_cell, object_cell, read_manifest, run_cells

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--teacher", default="size-bands")
    args = ap.parse_args()
    policies = {
        "default": str(ROOT / "policies" / "default.onnx"),
        "teacher": str(teacher_path(args.teacher)),
    }
    entries = read_manifest(ROOT / "tests" / "data" / "meshes" / "heldout.json")
    groups = {
        "sized objects, from above": lambda p: [object_cell(p, n) for n in OBJECTS],
        "sized objects, by the planner": lambda p: [object_cell(p, n, approach="auto") for n in OBJECTS],
        "held-out meshes, from above": lambda p: [mesh_cell(p, e) for e in entries],
        "held-out meshes, by the planner": lambda p: [mesh_cell(p, e, "auto") for e in entries],
    }
    cells = [c for p in policies.values() for make in groups.values() for c in make(p)]
    results = run_cells(cells, args.episodes, args.workers)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; {args.episodes} episodes a cell")
    print("| cells | policy | Sim | hold success | max penetration mm | cells held in every episode |")
    print("|---|---|---|---|---|---|")
    for group, make in groups.items():
        for name, p in policies.items():
            rs: list[CellResult] = [results[c] for c in make(p)]
            print(
                f"| {group} ({len(rs)}) | {name} | {np.mean([r.sim for r in rs]):.1%} | "
                f"{np.mean([r.hold for r in rs]):.0%} | {max(r.pen_mm for r in rs):.1f} | "
                f"{sum(r.hold == 1.0 for r in rs)} |"
            )


if __name__ == "__main__":
    main()
