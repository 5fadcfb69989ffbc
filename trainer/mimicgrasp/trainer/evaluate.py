"""``mimicgrasp-eval``: exported ONNX policies through the shared rollout (never the torch
model), side by side with the paper's figures and the two baselines; writes a markdown
report and PNG figures.

    mimicgrasp-eval policies/default.onnx --ablation policies --logs runs --out reports
    mimicgrasp-eval --runs reports/logs --out docs      (docs/RUNS.md: every training log)
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import multiprocessing as mp
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mimicgrasp.core import meshes
from mimicgrasp.core.approach import ATTEMPTS_DEFAULT, NUDGE_M, candidates
from mimicgrasp.core.baselines import CurlUntilContactPolicy, ReplayPolicy
from mimicgrasp.core.hand import HAND_PRESETS, HandSpec
from mimicgrasp.core.objects import MESH, SHAPES, ObjectSpec
from mimicgrasp.core.parallel import one_blas_thread
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import Policy, best_candidate, rollout, until_held

from .config import TEACHERS, load_teacher, preset_of
from .version import code_version

# The paper's results (METHOD section 11), fractions.
PAPER_TABLE2 = {"imitation": (0.8970, 0.0897), "adaptation": (0.7543, 0.0132), "ours": (0.8642, 0.0159)}
PAPER_TABLE3 = {"cube": (0.8377, 0.0189), "cylinder": (0.8208, 0.0169), "sphere": (0.8642, 0.0159)}
PAPER_TABLE4 = {0.3: (0.7421, 0.0752), 1.2: (0.6796, 0.0673), 0.75: (0.8588, 0.0130)}
ABLATION = ("paper-imitation", "paper-adaptation", "paper-deepmimic", "paper-ours")
TRAIN_SCALES = (0.5, 0.75, 1.0)
HANDS = ("short", "long", "mixed")  # the retargeted presets of hand.HAND_PRESETS
# Hands between and beside the paper's, that users send (finger_scale): whole hands a little
# smaller or larger, and two with a scale per finger (thumb to little). The report measures
# the default on them too, so that no claim rests on the paper's three hands alone.
OTHER_HANDS: dict[str, float | tuple[float, ...]] = {
    "0.85x": 0.85,
    "0.95x": 0.95,
    "1.05x": 1.05,
    "1.15x": 1.15,
    "per-finger A (0.8, 1.2, 0.9, 1.1, 0.75)": (0.8, 1.2, 0.9, 1.1, 0.75),
    "per-finger B (1.25, 0.9, 1.1, 0.8, 1.0)": (1.25, 0.9, 1.1, 0.8, 1.0),
}


def hand_of(name: str) -> HandSpec:
    """A cell's hand: a preset of hand.HAND_PRESETS or one of OTHER_HANDS."""
    return HAND_PRESETS[name] if name in HAND_PRESETS else HandSpec.from_scale(OTHER_HANDS[name])


_LYING_X = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))  # 90 degrees about world X, (x, y, z, w)
_ACROSS = (0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5))  # about world Y: along the palm's width

# Sized objects the report measures (the "any object" issue's grid and more of our own), by
# name. No training or tuning draws them: the trainer draws extents from continuous ranges
# (vecenv.sample_sized), and nothing is chosen on these cells.
OBJECTS: dict[str, ObjectSpec] = {
    "box 5x5x12 cm standing": ObjectSpec("box", size_xyz=(0.05, 0.05, 0.12)),
    "box 12x7x4 cm flat": ObjectSpec("box", size_xyz=(0.12, 0.07, 0.04)),
    "box 6 cm cube": ObjectSpec("box", size_xyz=(0.06, 0.06, 0.06)),
    "box 3x8x15 cm lying": ObjectSpec("box", size_xyz=(0.03, 0.08, 0.15), orientation=_LYING_X),
    "cylinder r 3.3 h 12 cm standing": ObjectSpec("cylinder", radius=0.033, height=0.12),
    "cylinder r 2 h 18 cm lying": ObjectSpec("cylinder", radius=0.02, height=0.18, orientation=_LYING_X),
    "cylinder r 3.5 h 20 cm lying across": ObjectSpec(
        "cylinder", radius=0.035, height=0.20, orientation=_ACROSS
    ),
    "cylinder r 4 h 8 cm standing": ObjectSpec("cylinder", radius=0.04, height=0.08),
    "capsule r 2 h 11 cm standing": ObjectSpec("capsule", radius=0.02, height=0.11),
    "capsule r 2 h 11 cm lying across": ObjectSpec("capsule", radius=0.02, height=0.11, orientation=_ACROSS),
    "capsule r 1.5 h 14 cm lying": ObjectSpec("capsule", radius=0.015, height=0.14, orientation=_LYING_X),
    "ellipsoid 9x6x5 cm": ObjectSpec("ellipsoid", size_xyz=(0.09, 0.06, 0.05)),
    "ellipsoid 4x4x10 cm standing": ObjectSpec("ellipsoid", size_xyz=(0.04, 0.04, 0.10)),
    "sphere r 3 cm": ObjectSpec("sphere", radius=0.03),
    "sphere r 5 cm": ObjectSpec("sphere", radius=0.05),
    "sphere r 1.5 cm": ObjectSpec("sphere", radius=0.015),
}


PLANNER_NOTE = (
    "From above: the paper's approach. The planner: as `POST /grasp` answers by default, the"
    f" planner's approaches in its order, then its seats from above nudged {NUDGE_M * 100:g} cm,"
    f' while none holds, at most {ATTEMPTS_DEFAULT} rollouts (docs/API.md "Approaches", `attempts`).'
)
EVAL_DECOMPOSE_S = 600.0  # s: the convex decomposition's wall-clock bound for a manifest's mesh
MESH_KEY = "mesh:"  # a Cell.obj naming a file of a mesh manifest: "mesh:<path>"


@dataclass(frozen=True)
class MeshEntry:
    """One mesh of a manifest (``--meshes``, e.g. tests/data/meshes/heldout.json): uploaded
    as POST /objects would (meshes.load) at its ``size_m`` with its ``up`` axis."""

    name: str
    path: str
    size_m: float
    up: str
    content_type: str


def read_manifest(path: Path) -> list[MeshEntry]:
    data = json.loads(path.read_text())
    return [
        MeshEntry(
            m["name"] + f" ({m['format']})",
            str(path.parent / m["file"]),
            m["size_m"],
            m["up"],
            m["content_type"],
        )
        for m in data["meshes"]
    ]


@functools.cache
def _mesh_object(path: str, size: float, up: str, content_type: str) -> ObjectSpec:
    """The mesh object of a manifest's file, registered in this process (once)."""
    # Not a request: the decomposition may take what a loaded machine needs (the server's
    # bound is a setting; an evaluation's is this).
    limits = meshes.MeshLimits(decompose_s=EVAL_DECOMPOSE_S)
    asset = meshes.load(Path(path).read_bytes(), content_type, size=size, up=up, limits=limits)
    meshes.REGISTRY.put(asset)
    return ObjectSpec(shape=MESH, mesh=asset.id)


@dataclass(frozen=True)
class Cell:
    policy: str  # "replay", "curl" or a path to an ONNX file
    shape: str
    scale: float
    hand: str = "normal"
    obj: str = ""  # a key of OBJECTS, or MESH_KEY and a MeshEntry's JSON: that object
    approach: str = ""  # "": the paper's from above; "auto": the planner's, as a request answers

    def object_spec(self) -> ObjectSpec:
        if self.obj.startswith(MESH_KEY):
            e = json.loads(self.obj[len(MESH_KEY) :])
            return _mesh_object(e["path"], e["size_m"], e["up"], e["content_type"])
        return OBJECTS[self.obj] if self.obj else ObjectSpec(self.shape, self.scale)

    @property
    def label(self) -> str:
        return json.loads(self.obj[len(MESH_KEY) :])["name"] if self.obj.startswith(MESH_KEY) else self.obj


def object_cell(policy: str, name: str, hand: str = "normal", approach: str = "") -> Cell:
    return Cell(policy, OBJECTS[name].shape, -1.0, hand, name, approach)


def mesh_cell(policy: str, entry: MeshEntry, approach: str = "") -> Cell:
    key = MESH_KEY + json.dumps(entry.__dict__, sort_keys=True)
    return Cell(policy, MESH, -1.0, "normal", key, approach)


@dataclass(frozen=True)
class CellResult:
    cell: Cell
    sim: float
    eta: float
    hold: float
    slip_mm: float
    pen_mm: float
    all_five: float
    eta_m: float = math.nan  # eq. 16 as the paper writes it, ||dc|| m / lambda; the paper's form only


def make_policy(spec: str) -> Policy:
    if spec == "replay":
        return ReplayPolicy()
    if spec == "curl":
        return CurlUntilContactPolicy()
    if Path(spec).resolve().parent == TEACHERS.resolve():
        return load_teacher(spec)  # measured at today's physics step, maybe not its own
    return OnnxPolicy(spec)


def _aggregate(cell: Cell, rs: Sequence[CellResult]) -> CellResult:
    """Means over episodes or cells; penetration is the worst one."""
    return CellResult(
        cell,
        sim=float(np.mean([r.sim for r in rs])),
        eta=float(np.mean([r.eta for r in rs])),
        hold=float(np.mean([r.hold for r in rs])),
        slip_mm=float(np.mean([r.slip_mm for r in rs])),
        pen_mm=float(np.max([r.pen_mm for r in rs])),
        all_five=float(np.mean([r.all_five for r in rs])),
        eta_m=_nanmean([r.eta_m for r in rs]),
    )


def _nanmean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def run_cell(args: tuple[Cell, int]) -> CellResult:
    cell, episodes = args
    policy = make_policy(cell.policy)
    episodes_ = []
    for s in range(episodes):
        obj, hand = cell.object_spec(), hand_of(cell.hand)
        if cell.approach == "auto":  # as the service answers: the planner's, physics-checked in turn
            tried = until_held(
                lambda a: rollout(policy, obj, hand, seed=s, approach=a),  # noqa: B023 (called here)
                candidates(obj, hand, "auto")[:ATTEMPTS_DEFAULT],
            )
            m = tried[best_candidate(tried)].metrics
        else:
            m = rollout(policy, obj, hand, seed=s).metrics
        episodes_.append(
            CellResult(
                cell,
                m.sim,
                m.eta,
                float(m.hold_success),
                m.slip_mm,
                m.max_penetration_mm,
                float(m.all_fingertips_touched),
                math.nan if m.eta_m_per_lambda is None else m.eta_m_per_lambda,
            )
        )
    return _aggregate(cell, episodes_)


def run_cells(cells: Sequence[Cell], episodes: int, workers: int) -> dict[Cell, CellResult]:
    jobs = [(c, episodes) for c in cells]
    if workers <= 1:
        return {r.cell: r for r in map(run_cell, jobs)}
    with mp.get_context("spawn").Pool(workers, initializer=one_blas_thread) as pool:
        return {r.cell: r for r in pool.imap_unordered(run_cell, jobs)}


def _mean(
    results: dict[Cell, CellResult],
    pol: str,
    shapes: Sequence[str],
    scales: Sequence[float],
    hand: str = "normal",
    approach: str = "",
) -> CellResult:
    rs = [results[Cell(pol, s, lam, hand, "", approach)] for s in shapes for lam in scales]
    return _aggregate(Cell(pol, "+".join(shapes), -1.0, hand, "", approach), rs)


def _row(label: str, r: CellResult, paper: tuple[float, float] | None = None) -> str:
    p = f"{paper[0]:.2%} | {paper[1]:.2%}" if paper else "– | –"
    eta_m = f"{r.eta_m:.2%}" if math.isfinite(r.eta_m) else "–"
    return (
        f"| {label} | {r.sim:.2%} | {r.eta:.2%} | {eta_m} | {p} | {r.hold:.0%} | {r.slip_mm:.1f} |"
        f" {r.pen_mm:.1f} | {r.all_five:.0%} |"
    )


# eta: over the object's size (metrics.py); eta m/lambda: eq. 16 as written, the paper's unit.
HEADER = (
    "| | Sim | eta | eta m/lambda | paper Sim | paper eta | hold success | slip mm | max penetration mm"
    " | five-tip contact |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)


def report(
    default: str, ablation: dict[str, str], results: dict[Cell, CellResult], episodes: int
) -> list[str]:
    pols = {"learned": default, "replay": "replay", "curl until contact": "curl"}
    out = [
        f"Each cell: mean of {episodes} episodes (seeds 0-{episodes - 1});"
        " max penetration is the worst episode.",
        "",
    ]
    out += ["## Table 2: reward settings on the sphere (lambda 0.5, 0.75, 1.0)", "", HEADER]
    for name in ABLATION:
        if name in ablation:
            setting = name.removeprefix("paper-")
            out.append(
                _row(
                    setting,
                    _mean(results, ablation[name], ["sphere"], TRAIN_SCALES),
                    PAPER_TABLE2.get(setting),
                )
            )
    out += ["", "## Table 3: shapes (lambda 0.5, 0.75, 1.0)", "", HEADER]
    for shape in SHAPES:
        for label, pol in pols.items():
            out.append(
                _row(
                    f"{shape}, {label}",
                    _mean(results, pol, [shape], TRAIN_SCALES),
                    PAPER_TABLE3[shape] if label == "learned" else None,
                )
            )
    out.append(_row("all shapes, learned", _mean(results, default, SHAPES, TRAIN_SCALES)))
    out += ["", "## Table 4: sizes (all shapes)", "", HEADER]
    for lam in (0.3, 0.75, 1.2):
        for label, pol in pols.items():
            out.append(
                _row(
                    f"lambda {lam}, {label}",
                    _mean(results, pol, SHAPES, [lam]),
                    PAPER_TABLE4[lam] if label == "learned" else None,
                )
            )
    out += ["", "## Retargeted hands, unchanged policy (all shapes, lambda 0.5, 0.75, 1.0)", "", HEADER]
    served = any(c.approach == "auto" and c.hand != "normal" for c in results)
    for hand in HANDS:
        for label, pol in pols.items():
            out.append(_row(f"{hand} hand, {label}", _mean(results, pol, SHAPES, TRAIN_SCALES, hand)))
        if served:
            out.append(
                _row(f"{hand} hand, the planner", _mean(results, default, SHAPES, TRAIN_SCALES, hand, "auto"))
            )
    out += ["", "## Other hands, unchanged policy (all shapes, lambda 0.5, 0.75, 1.0)", "", PLANNER_NOTE]
    out += ["", HEADER]
    kinds = ("", "auto") if served else ("",)
    each = {(h, a): _mean(results, default, SHAPES, TRAIN_SCALES, h, a) for h in OTHER_HANDS for a in kinds}
    for hand in OTHER_HANDS:
        out.append(_row(f"{hand} hand, learned", each[hand, ""]))
    if served:
        out += [_row(f"{hand} hand, the planner", each[hand, "auto"]) for hand in OTHER_HANDS]
        for approach, how in (("", "from above"), ("auto", "the planner's approach")):
            rs = [each[h, approach] for h in OTHER_HANDS]
            out.append(_row(f"every other hand, {how}", _aggregate(rs[0].cell, rs)))
    out += [
        "",
        "## Sized objects (the standard hand; eta normalised by each object's characteristic size)",
        "",
        PLANNER_NOTE,
        "",
        HEADER,
    ]
    sized = {name: results[object_cell(default, name)] for name in OBJECTS}
    for name, r in sized.items():
        out.append(_row(name, r))
    for family in sorted({o.shape for o in OBJECTS.values()}):
        rs = [r for name, r in sized.items() if OBJECTS[name].shape == family]
        out.append(_row(f"every {family}", _aggregate(rs[0].cell, rs)))
    planned = [
        results[c] for c in results if c.policy == default and c.approach == "auto" and c.obj in OBJECTS
    ]
    for name in OBJECTS if planned else ():
        out.append(_row(f"{name}, the planner", results[object_cell(default, name, approach="auto")]))
    if planned:
        out.append(_row("every sized object, the planner's approach", _aggregate(planned[0].cell, planned)))
    mesh_cells = sorted(
        (c for c in results if c.policy == default and c.obj.startswith(MESH_KEY)),
        key=lambda c: (c.label, c.approach),
    )
    if mesh_cells:
        out += [
            "",
            "## Held-out meshes (real third-party files no training or tuning saw; the standard hand)",
            "",
            PLANNER_NOTE,
            "",
            HEADER,
        ]
        for c in mesh_cells:
            out.append(_row(f"{c.label}, {'the planner' if c.approach else 'from above'}", results[c]))
        for approach in ("", "auto"):
            rs = [results[c] for c in mesh_cells if c.approach == approach]
            if rs:
                how = "the planner's approach" if approach else "from above"
                out.append(_row(f"every held-out mesh, {how}", _aggregate(rs[0].cell, rs)))
    out.append(
        _row(
            "every sized object", _aggregate(object_cell(default, next(iter(OBJECTS))), list(sized.values()))
        )
    )
    return out


# The cells a new default is chosen on (the targets of the trainer's issue), by group.
TARGET_GROUPS: dict[str, list[tuple[str, float, str]]] = {
    "lambda 0.5-1.0": [(s, lam, "normal") for s in SHAPES for lam in TRAIN_SCALES],
    "lambda 0.3": [(s, 0.3, "normal") for s in SHAPES],
    "lambda 1.2": [(s, 1.2, "normal") for s in SHAPES],
    **{f"{h} hand": [(s, lam, h) for s in SHAPES for lam in TRAIN_SCALES] for h in HANDS},
}


def eval_plan(default: str, ablation: dict[str, str], mesh_entries: Sequence[MeshEntry] = ()) -> list[Cell]:
    cells: list[Cell] = []
    for pol in (default, "replay", "curl"):
        cells += [Cell(pol, *c) for group in TARGET_GROUPS.values() for c in group]
    cells += [
        Cell(default, s, lam, h, "", a)
        for h in (*HANDS, *OTHER_HANDS)
        for s in SHAPES
        for lam in TRAIN_SCALES
        for a in ("", "auto")
    ]
    cells += [object_cell(default, name, approach=a) for name in OBJECTS for a in ("", "auto")]
    cells += [mesh_cell(default, e, a) for e in mesh_entries for a in ("", "auto")]
    for path in ablation.values():
        cells += [Cell(path, "sphere", lam) for lam in TRAIN_SCALES]
    return list(dict.fromkeys(cells))


def target_summary(policies: Sequence[str], episodes: int, workers: int) -> list[str]:
    """A markdown table: each policy's mean Sim, hold success and worst penetration per
    target group, side by side, to choose between candidates."""
    cells = [Cell(p, *c) for p in policies for group in TARGET_GROUPS.values() for c in group]
    results = run_cells(cells, episodes, workers)
    head = "| policy | " + " | ".join(f"{g}: Sim / hold / pen" for g in TARGET_GROUPS) + " |"
    lines = [head, "|" + "---|" * (len(TARGET_GROUPS) + 1)]
    for p in policies:
        row = []
        for group in TARGET_GROUPS.values():
            rs = [results[Cell(p, *c)] for c in group]
            sim, hold, pen = (
                np.mean([r.sim for r in rs]),
                np.mean([r.hold for r in rs]),
                max(r.pen_mm for r in rs),
            )
            row.append(f"{sim:.1%} / {hold:.0%} / {pen:.1f} mm")
        lines.append(f"| `{Path(p).name}` | " + " | ".join(row) + " |")
    return lines


def return_curves(logs: Path, out: Path) -> Path | None:
    """Fig. 6: mean episode return per update of the four reward settings (reruns with
    other seeds as thin lines of the same colour)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = False
    for i, name in enumerate(ABLATION):
        # The shipped run's curve, and thin ones for its reruns with other seeds.
        for k, path in enumerate(seed_runs(logs, name)):
            rows = list(csv.DictReader(path.open()))
            steps = [float(r["env_steps"]) for r in rows]
            ret = [float(r["episode/return"]) for r in rows]
            shipped = k == 0
            label = name.removeprefix("paper-") if shipped else None
            ax.plot(
                steps,
                ret,
                color=f"C{i}",
                lw=1.5 if shipped else 0.6,
                alpha=1.0 if shipped else 0.6,
                label=label,
            )
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return (each setting's own reward)")
    ax.set_title("Cumulative return per episode (cf. paper Fig. 6)")
    ax.legend()
    fig.tight_layout()
    target = out / "return_curves.png"
    fig.savefig(target, dpi=120)
    plt.close(fig)
    return target


@dataclass(frozen=True)
class Convergence:
    """How soon one training run got good (5-update moving averages of its log)."""

    first_return: float
    final_return: float  # mean of the last 10 averaged updates
    steps_to_gain: float | None  # first step at 90% of its own return gain; None: never
    steps_to_hold: float | None  # first step with hold success >= 0.8 in training; None: never


def run_convergence(rows: Sequence[dict[str, str]]) -> Convergence:
    """The two criteria of Fig. 6 in numbers, from one run's log.csv rows."""
    steps = np.array([float(r["env_steps"]) for r in rows])[4:]
    ret = np.convolve([float(r["episode/return"]) for r in rows], np.ones(5) / 5, mode="valid")
    hold = np.convolve([float(r["episode/hold_success"]) for r in rows], np.ones(5) / 5, mode="valid")
    final = float(ret[-10:].mean())
    gain = ret >= ret[0] + 0.9 * (final - ret[0])
    to_gain = float(steps[int(np.argmax(gain))]) if final > ret[0] else None
    to_hold = float(steps[int(np.argmax(hold >= 0.8))]) if np.any(hold >= 0.8) else None
    return Convergence(float(ret[0]), final, to_gain, to_hold)


def seed_runs(logs: Path, name: str) -> list[Path]:
    """The log of run ``name`` and of its reruns with other seeds (``name-s1``, ...): a runs
    folder's ``<run>/log.csv`` or reports/logs' ``<run>.csv``."""
    found = [logs / name / "log.csv", *sorted(logs.glob(f"{name}-s[0-9]*/log.csv"))]
    found += [logs / f"{name}.csv", *sorted(logs.glob(f"{name}-s[0-9]*.csv"))]
    return [p for p in found if p.exists()]


def _steps_cell(values: Sequence[float | None]) -> str:
    """Mean over the runs and each run's figure; a run that never got there is named."""
    each = ", ".join("never" if v is None else f"{v / 1000:,.0f}k" for v in values)
    reached = [v for v in values if v is not None]
    if len(values) == 1:
        return each
    if len(reached) < len(values):
        return f"never in {len(values) - len(reached)} of {len(values)} ({each})"
    return f"{np.mean(reached) / 1000:,.0f}k ({each})"


def convergence(logs: Path) -> list[str]:
    """Fig. 6 in numbers: how soon each Table 2 setting got good, by two criteria (5-update
    moving averages): 90% of its own return gain, and hold success >= 0.8 in training; over
    every seed of the setting found (mean, then each run's)."""
    out = [
        "| setting | runs (seeds) | return first -> last | steps to 90% of the gain | "
        "steps to hold success >= 80% |",
        "|---|---|---|---|---|",
    ]
    for name in ABLATION:
        paths = seed_runs(logs, name)
        if not paths:
            continue
        runs = [run_convergence(list(csv.DictReader(p.open()))) for p in paths]
        first = np.mean([r.first_return for r in runs])
        final = np.mean([r.final_return for r in runs])
        to_gain = _steps_cell([r.steps_to_gain for r in runs])
        to_hold = _steps_cell([r.steps_to_hold for r in runs])
        setting = name.removeprefix("paper-")
        out.append(f"| {setting} | {len(runs)} | {first:.1f} -> {final:.1f} | {to_gain} | {to_hold} |")
    return out


RUNS_HEADER = """# Training runs

Written by `make runs` (`mimicgrasp-eval --runs reports/logs --out docs`) from the training
logs in `reports/logs/`; do not edit by hand. One row a log: its updates, environment steps
and wall time, and its training episodes' means over the last 10 updates (each update is one
episode from each of its environments, on the run's own task and hands, so runs of different
tasks do not compare; the penetration is each episode's worst, averaged). How the shipped
policies were chosen: `docs/TRAINING.md`; their measured figures: `reports/EVAL.md`.
"""


def runs_table(logs: Path) -> list[str]:
    """Markdown table of every ``<run>.csv`` training log in ``logs`` (log.csv's columns)."""
    out = [
        "| run | updates | env steps | minutes | return | Sim | hold success | worst penetration mm |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for path in sorted(logs.glob("*.csv")):
        rows = list(csv.DictReader(path.open()))
        if not rows:
            continue
        last = rows[-10:]

        def mean(key: str, rows: Sequence[dict[str, str]] = last) -> float:
            return float(np.mean([float(r[key]) for r in rows]))

        out.append(
            f"| {path.stem} | {rows[-1]['update']} | {int(float(rows[-1]['env_steps'])):,} | "
            f"{float(rows[-1]['wall_s']) / 60:.1f} | {mean('episode/return'):.1f} | "
            f"{mean('episode/sim'):.1%} | {mean('episode/hold_success'):.0%} | "
            f"{mean('episode/max_penetration_mm'):.1f} |"
        )
    return out


def runs_page(logs: Path) -> str:
    return RUNS_HEADER + "\n" + "\n".join(runs_table(logs)) + "\n"


def shape_figure(default: str, results: dict[Cell, CellResult], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    labels = {"learned": default, "replay": "replay", "curl": "curl"}
    x = np.arange(len(SHAPES))
    for k, (metric, title) in enumerate((("sim", "Sim"), ("eta", "eta"), ("hold", "hold success"))):
        for j, (label, pol) in enumerate(labels.items()):
            vals = [getattr(_mean(results, pol, [s], TRAIN_SCALES), metric) for s in SHAPES]
            axes[k].bar(x + 0.27 * (j - 1), vals, 0.27, label=label)
        if metric in ("sim", "eta"):
            paper = [PAPER_TABLE3[s][0 if metric == "sim" else 1] for s in SHAPES]
            axes[k].scatter(x, paper, color="k", marker="_", s=400, label="paper", zorder=3)
        axes[k].set_xticks(x, SHAPES)
        axes[k].set_title(title)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    target = out / "shapes.png"
    fig.savefig(target, dpi=120)
    plt.close(fig)
    return target


def size_figure(default: str, results: dict[Cell, CellResult], out: Path) -> Path:
    """Hold success against the object's characteristic size (cm): the paper's forms at every
    lambda of the report and the sized objects, the standard hand."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for shape in SHAPES:
        pts = sorted(
            (c.object_spec().size * 100, r.hold)
            for c, r in results.items()
            if c.policy == default and c.hand == "normal" and not c.obj and c.shape == shape
        )
        ax.plot(*zip(*pts, strict=True), marker="o", label=f"{shape} (lambda)")
    sized = [
        (c.object_spec().size * 100, r.hold) for c, r in results.items() if c.policy == default and c.obj
    ]
    ax.scatter(*zip(*sized, strict=True), marker="s", color="k", label="sized objects", zorder=3)
    ax.set_xlabel("characteristic size, cm")
    ax.set_ylabel("hold success")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=7)
    fig.tight_layout()
    target = out / "sizes.png"
    fig.savefig(target, dpi=120)
    plt.close(fig)
    return target


def _run_words(cfg: dict[str, object], where: str) -> str:
    """A run by its preset (the recipe that remakes it); a run of no preset by its name."""
    name = preset_of(cfg)
    if name:
        return f"preset `{name}`{where}"
    return f"run `{cfg.get('name', '?')}`{where}, no preset (its config is in the ONNX metadata)"


def components(metadata: dict[str, str]) -> list[dict[str, Any]]:
    """The runs in an exported policy: its components if composed (the size-band teacher's
    file, docs/TRAINING.md "The size-band teacher"), else itself
    (with the band lambda covers entirely). Each names its lambda band ("scale_band": [lo, hi],
    "outside", "below", "above" or "all") and the hands it acts for ("hands": "standard",
    "retargeted" or "all"; compositions written before the hand gate have none, so "all")."""
    if "components" in metadata:
        parts: list[dict[str, Any]] = json.loads(metadata["components"])
        return [{"hands": "all", **part} for part in parts]
    return [{**metadata, "scale_band": "all", "hands": "all"}]


def _run_lines(meta: dict[str, Any], indent: str) -> list[str]:
    """The card's lines on one training run (a policy's own metadata, or a component's)."""
    cfg = json.loads(str(meta.get("training_config", "{}")))
    task = cfg.get("task", {})
    wall = float(meta.get("training_wall_s", "nan"))
    band = meta["scale_band"]
    scope = [
        {"all": "", **{side: f"lambda {side} the band" for side in ("outside", "below", "above")}}.get(
            str(band), f"lambda in {band}"
        ),
        {"standard": "the standard hand", "retargeted": "every other hand"}.get(meta["hands"], ""),
    ]
    where = f" ({', '.join(filter(None, scope))})" if any(scope) else ""
    lines = [
        f"- {_run_words(cfg, where)}, reward setting `{meta.get('reward_setting', '?')}`",
        f"- training: {int(meta.get('training_steps', 0)):,} environment steps in {wall / 60:.1f} min "
        f"on {meta.get('training_machine', '?')}",
        f"- objects: {', '.join(task.get('shapes', []))}, lambda in {task.get('scale_range')}, "
        f"randomised hands {task.get('hand_randomisation', 0):.0%} of episodes",
        f"- trained with code {meta.get('code_version', '?')}, torch {meta.get('torch_version', '?')}",
    ]
    if cfg.get("init_from"):
        lines.append(
            "- curriculum: this run started from the network of its preset's earlier stage"
            ' (docs/TRAINING.md "Commands"); the steps and time above are this stage\'s alone'
        )
    return [indent + line for line in lines]


def model_card(path: str, results: dict[Cell, CellResult], sphere_only: bool, measured_with: str) -> str:
    """A policy's card: what it is, how it was trained, and what it scored."""
    info = OnnxPolicy(path).info
    meta = info.metadata
    parts = components(meta)
    lines = [
        f"# Policy `{Path(path).stem}`",
        "",
        f"- file: `{Path(path).name}`, sha256 `{info.sha256[:16]}`",
    ]
    if len(parts) > 1:
        lines.append(
            f"- composed of {len(parts)} runs in one graph, chosen by the object's size lambda"
            + (" and the hand's size" if any(p["hands"] != "all" for p in parts) else "")
            + ' (docs/TRAINING.md "The size-band teacher"), with the reward settings'
            + f" `{meta.get('reward_setting', '?')}` between them:"
        )
    if "stages" not in meta:
        for part in parts:
            lines += _run_lines(part, indent="  " if len(parts) > 1 else "")
    else:
        stages = json.loads(meta["stages"])
        cfg = json.loads(meta.get("training_config", "{}"))
        task = cfg.get("task", {})
        n = f"{len(stages)} stage{'' if len(stages) == 1 else 's'}"
        lines += [
            f"- one network, trained by `mimicgrasp-train {Path(path).stem}` in {n} with "
            f"code {meta.get('code_version', '?')}, torch {meta.get('torch_version', '?')}, on "
            f"{meta.get('training_machine', '?')}:",
            *(f"  - preset `{st['preset']}`: {st['steps']:,} steps in {st['minutes']} min" for st in stages),
            f"- observation layout `{cfg.get('obs_layout', 'paper')}`; reward settings "
            f"`{meta.get('reward_setting', '?')}`; objects: {', '.join(task.get('shapes', []))} with lambda "
            f"in {task.get('scale_range')}, procedural objects in {task.get('procedural_share', 0):.0%} of "
            f"episodes and sized primitives in {task.get('sized_share', 0):.0%} of the rest; the planner's "
            f"approaches in {task.get('approach_share', 0):.0%}; randomised hands (finger scales "
            f"{task.get('finger_scale_range')}) in {task.get('hand_randomisation', 0):.0%}",
        ]
    lines.append(f"- the results below measured with code {measured_with}")
    lines += [
        "",
        "Results (mimicgrasp-eval, 10 episodes a cell unless the report says otherwise):",
        "",
        HEADER,
    ]
    shapes = ["sphere"] if sphere_only else list(SHAPES)
    for shape in shapes:
        for lam in TRAIN_SCALES:
            cell = Cell(path, shape, lam)
            if cell in results:
                lines.append(_row(f"{shape} {lam}", results[cell]))
    if not sphere_only:
        for lam in (0.3, 1.2):
            lines.append(_row(f"all shapes, lambda {lam}", _mean(results, path, SHAPES, [lam])))
        for hand in HANDS:
            lines.append(_row(f"{hand} hand", _mean(results, path, SHAPES, TRAIN_SCALES, hand)))
        others = [_mean(results, path, SHAPES, TRAIN_SCALES, h) for h in OTHER_HANDS]
        lines.append(_row(f"the {len(others)} other hands of the report", _aggregate(others[0].cell, others)))
        sized = [results[object_cell(path, name)] for name in OBJECTS if object_cell(path, name) in results]
        if sized:
            lines.append(
                _row(f"the {len(sized)} sized objects of the report", _aggregate(sized[0].cell, sized))
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="mimicgrasp-eval", description=__doc__.splitlines()[0])
    ap.add_argument("policy", nargs="?", help="the ONNX policy to evaluate (or a baseline: replay, curl)")
    ap.add_argument(
        "--ablation", type=Path, help="folder holding paper-{imitation,adaptation,deepmimic,ours}.onnx"
    )
    ap.add_argument(
        "--logs", type=Path, help="runs folder, or reports/logs, with each ablation run's log (return curves)"
    )
    ap.add_argument("--episodes", type=int, default=10, help="episodes per cell (the paper: 10)")
    ap.add_argument("--workers", type=int, default=2, help="evaluation processes")
    ap.add_argument("--out", type=Path, default=Path("reports"), help="where the report and figures go")
    ap.add_argument(
        "--cards", action="store_true", help="write <policy>.md model cards beside the ONNX files"
    )
    ap.add_argument(
        "--against",
        nargs="+",
        metavar="ONNX",
        help="only compare the policy with these candidates on the target cells (writes nothing)",
    )
    ap.add_argument(
        "--runs", type=Path, metavar="LOGS", help="only write RUNS.md, the table of the training logs in LOGS"
    )
    ap.add_argument(
        "--meshes",
        type=Path,
        metavar="MANIFEST",
        help="also grasp the meshes of this manifest (tests/data/meshes/heldout.json: held out)",
    )
    args = ap.parse_args(argv)
    if args.runs:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "RUNS.md").write_text(runs_page(args.runs))
        return
    if args.policy is None:
        ap.error("a policy is needed (or --runs LOGS)")
    if args.against:
        for p in [args.policy, *args.against]:
            make_policy(p)  # refuse a missing or mismatched policy before any work
        print("\n".join(target_summary([args.policy, *args.against], args.episodes, args.workers)))
        return
    ablation = {}
    if args.ablation:
        ablation = {
            n: str(args.ablation / f"{n}.onnx") for n in ABLATION if (args.ablation / f"{n}.onnx").exists()
        }
    OnnxPolicy(args.policy)  # refuse a mismatched policy before any work
    version = code_version()  # before this run writes its report into the tree
    t0 = time.perf_counter()
    entries = read_manifest(args.meshes) if args.meshes else []
    results = run_cells(eval_plan(args.policy, ablation, entries), args.episodes, args.workers)
    args.out.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# Evaluation of `{Path(args.policy).name}`",
        "",
        *report(args.policy, ablation, results, args.episodes),
    ]
    figs = [shape_figure(args.policy, results, args.out), size_figure(args.policy, results, args.out)]
    if args.logs:
        curve = return_curves(args.logs, args.out)
        if curve:
            figs.append(curve)
        lines += ["", "## Convergence of the Table 2 runs (Fig. 6)", "", *convergence(args.logs)]
    lines += ["", "## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figs]
    lines += ["", f"Evaluated in {time.perf_counter() - t0:.0f} s with code {version}."]
    text = "\n".join(lines) + "\n"
    (args.out / "EVAL.md").write_text(text)
    if args.cards:
        cards = [(args.policy, False)] + [(path, True) for path in ablation.values()]
        for path, sphere_only in cards:
            Path(path).with_suffix(".md").write_text(model_card(path, results, sphere_only, version))
    print(text)
    bad = [c for c, r in results.items() if not all(math.isfinite(v) for v in (r.sim, r.eta, r.slip_mm))]
    if bad:
        raise SystemExit(f"non-finite metrics in {len(bad)} cells")


if __name__ == "__main__":
    main()
