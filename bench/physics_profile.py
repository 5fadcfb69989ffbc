"""Where a grasp's physics spends its time, printed as tables (docs/DESIGN.md "Physics cost").

One served grasp (the default policy, closed loop, through env.step as the server runs it) on
each cell given; per phase of the episode (approach, close, settle, lift, hold): mj_step's
time by stage from MuJoCo's own timers (``MjData.timer``), contacts and constraint rows per
physics step, and which geom pairs touch (the share of physics steps with that pair in the
contact list). Then the lean capsule-hand floor (the issue's yardstick) per simulated
second, for scale.

Run: .venv/bin/python bench/physics_profile.py [--cells sphere:0.75 cube:1.0 ...] [--repeats 3]
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from mimicgrasp.core import env
from mimicgrasp.core.config import SUBSTEPS
from mimicgrasp.core.hand import MAX_DOF_SPEED
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import Timeline, load_default_reference

LEAN_FLOOR = Path(__file__).parent / "lean_hand_floor.xml"
T = mujoco.mjtTimer
# mj_step's stages (MuJoCo's timers): position (kinematics, inertia, collision, constraint
# making), velocity, actuation, constraint solving, the integrator. Collision is split into
# broad and narrow phase. "other" is mj_step less their sum (passive forces, sensors, energy).
STAGES = {
    "kinematics": T.mjTIMER_POS_KINEMATICS,
    "inertia": T.mjTIMER_POS_INERTIA,
    "collision broad": T.mjTIMER_COL_BROAD,
    "collision narrow": T.mjTIMER_COL_NARROW,
    "make constraints": T.mjTIMER_POS_MAKE,
    "project": T.mjTIMER_POS_PROJECT,
    "velocity": T.mjTIMER_VELOCITY,
    "actuation": T.mjTIMER_ACTUATION,
    "solver": T.mjTIMER_CONSTRAINT,
    "advance": T.mjTIMER_ADVANCE,
}
PHASES = ("approach", "close", "settle", "lift", "hold")


def phase_of(step: int, n_steps: int, tl: Timeline) -> str:
    """The phase that control step ``step`` (1..n) ends in."""
    p = step / n_steps
    for name, end in zip(
        PHASES, (tl.approach_end, tl.close_end, tl.lift_start, tl.lift_end, 2.0), strict=True
    ):
        if p <= end:
            return name
    return PHASES[-1]


def timers(d: mujoco.MjData) -> np.ndarray:
    """Seconds so far: mj_step, then each of STAGES."""
    return np.array([d.timer[T.mjTIMER_STEP].duration] + [d.timer[t].duration for t in STAGES.values()])


@dataclass
class CellProfile:
    """Per phase: mj_step's time by stage (s; mj_step first, then STAGES), physics steps,
    contacts and constraint rows summed over them, and the steps with each geom pair."""

    dt: float
    time: dict[str, np.ndarray] = field(
        default_factory=lambda: {ph: np.zeros(1 + len(STAGES)) for ph in PHASES}
    )
    steps: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 0))
    ncon: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 0))
    nefc: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 0))
    pairs: dict[str, collections.Counter[tuple[str, str]]] = field(
        default_factory=lambda: {ph: collections.Counter() for ph in PHASES}
    )


def profile_cell(policy: OnnxPolicy, obj: ObjectSpec, seed: int = 0) -> CellProfile:
    """One closed-loop episode, stepped one physics step at a time exactly as env.step would
    (the servo targets set once per control step), to count contacts at every physics step."""
    ref = load_default_reference()
    state, obs = env.reset(np.random.default_rng(seed), obj, layout=policy.layout)
    sc, d, m = state.scene, state.data, state.scene.model
    out = CellProfile(float(m.opt.timestep))
    name = [_group(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or str(g)) for g in range(m.ngeom)]
    policy.reset()
    while not state.done:
        action = policy.act(obs)
        ph = phase_of(state.t + 1, ref.n_steps, ref.timeline)
        # env.step's servo targets, then its physics one step at a time.
        d.ctrl[sc.finger_act] = np.clip(action, -MAX_DOF_SPEED, MAX_DOF_SPEED)
        d.ctrl[sc.wrist_act] = state.wrist[state.t + 1]
        for _ in range(SUBSTEPS):
            before = timers(d)
            mujoco.mj_step(m, d)
            out.time[ph] += timers(d) - before
            out.steps[ph] += 1
            out.ncon[ph] += d.ncon
            out.nefc[ph] += d.nefc
            pairs = {(name[c.geom[0]], name[c.geom[1]]) for c in d.contact}
            out.pairs[ph].update(tuple(sorted(p)) for p in pairs)
        # Back to the environment: sense and observe as env.step does.
        state.t += 1
        if state.kernel is None:
            raise RuntimeError("the profile senses through the compiled step; env.NUMPY_REFERENCE is set")
        _, obs = state.kernel.sense(state.t)  # in the policy's own layout, as env.step gives it
    return out


def _group(geom: str) -> str:
    """Geom names folded by kind: fingers' segments as "<segment>_capsule", tips as "tip"."""
    if geom.endswith("_tip"):
        return "fingertip sphere"
    if geom.endswith("_capsule"):
        part = geom.split("_")[1] if "_" in geom else geom
        return f"{part} capsule"
    return geom


def lean_floor_per_sim_second(seconds: float = 2.0, keyframe: bool = False) -> float:
    """Wall seconds per simulated second of the lean capsule hand: mj_step from Python after
    500 warm-up steps, from its initial state (the floor's definition) or, with ``keyframe``,
    from its keyframe, the fingers closed on the ball."""
    m = mujoco.MjModel.from_xml_path(str(LEAN_FLOOR))
    d = mujoco.MjData(m)
    if keyframe:
        mujoco.mj_resetDataKeyframe(m, d, 0)
    for _ in range(500):
        mujoco.mj_step(m, d)
    n = int(seconds / m.opt.timestep)
    t0 = time.perf_counter()
    mujoco.mj_step(m, d, nstep=n)
    return (time.perf_counter() - t0) / seconds


def _row(label: str, values: list[float], fmt: str, tail: str = "") -> str:
    return f"| {label} | " + " | ".join(format(v, fmt) for v in values) + f" | {tail}"


def report(cells: list[ObjectSpec], policy: OnnxPolicy, repeats: int = 3) -> list[str]:
    """The tables; each time the least over ``repeats`` runs of the same (deterministic)
    episode, since a shared core's preemptions land inside MuJoCo's wall-clock timers."""
    out: list[str] = []
    dt = 0.0
    for obj in cells:
        r = profile_cell(policy, obj)
        for _ in range(repeats - 1):
            again = profile_cell(policy, obj)
            r.time = {ph: np.minimum(r.time[ph], again.time[ph]) for ph in PHASES}
        dt = r.dt
        total = sum(float(a[0]) for a in r.time.values())
        n_all = sum(r.steps.values())
        steps = [max(r.steps[ph], 1) for ph in PHASES]
        out += ["", f"## {obj.shape} lambda {obj.scale}: {n_all} physics steps, mj_step {total * 1e3:.1f} ms"]
        out += ["", "| µs per physics step | " + " | ".join(PHASES) + " | all | share |"]
        out.append("|---" * (len(PHASES) + 3) + "|")
        for i, stage in enumerate(["mj_step", *STAGES]):
            per = [float(r.time[ph][i]) / n * 1e6 for ph, n in zip(PHASES, steps, strict=True)]
            tot = sum(float(r.time[ph][i]) for ph in PHASES)
            out.append(_row(stage, per, ".1f", f"{tot / n_all * 1e6:.1f} | {tot / total:.0%} |"))
        for counts, label in ((r.ncon, "contacts / step"), (r.nefc, "constraint rows / step")):
            per = [counts[ph] / n for ph, n in zip(PHASES, steps, strict=True)]
            out.append(_row(label, per, ".1f", f"{sum(counts.values()) / n_all:.1f} | |"))
        out.append(_row("physics steps", [float(r.steps[ph]) for ph in PHASES], ".0f", f"{n_all} | |"))
        seen: collections.Counter[tuple[str, str]] = collections.Counter()
        for c in r.pairs.values():
            seen.update(c)
        out += ["", "| geom pair in contact (share of steps) | " + " | ".join(PHASES) + " |"]
        out.append("|---" * (len(PHASES) + 1) + "|")
        for pair, _ in seen.most_common():
            per = [r.pairs[ph][pair] / n for ph, n in zip(PHASES, steps, strict=True)]
            out.append(_row(f"{pair[0]} - {pair[1]}", per, ".0%"))
    ref = load_default_reference()
    duration = ref.n_steps * SUBSTEPS * dt
    for keyframe, words in ((False, "at rest, open"), (True, "closed on the ball (its keyframe)")):
        floor = min(lean_floor_per_sim_second(keyframe=keyframe) for _ in range(repeats))
        out.append(
            f"lean capsule-hand floor, {words}: {floor * 1e3:.2f} ms per simulated second;"
            f" x the grasp's {duration:.2f} s = {floor * duration * 1e3:.1f} ms"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, default=Path("policies/default.onnx"))
    ap.add_argument("--cells", nargs="+", default=["sphere:0.75", "cube:1.0", "cylinder:0.3"])
    ap.add_argument("--repeats", type=int, default=3, help="runs of each episode (the least time counts)")
    args = ap.parse_args()
    cells = [ObjectSpec(c.split(":")[0], float(c.split(":")[1])) for c in args.cells]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; MuJoCo {mujoco.__version__}")
    for line in report(cells, OnnxPolicy(args.policy), args.repeats):
        print(line)


if __name__ == "__main__":
    main()
