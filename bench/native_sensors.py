"""MuJoCo's native sensors against the compiled control step (_step.c), side by side.

The observation and sensing of a control step (env.sense + env.observe) three ways, on the
same physics (the default policy's actions for one grasp, replayed open loop):

- compiled: env.Kernel.advance, the servo targets, 10 physics steps and _step.c's sensing;
- native: sensors declared in the MjSpec (FRAMEPOS of the joint bodies and fingertips in the
  palm frame and relative to the object, GEOMDIST and GEOMFROMTO from each fingertip to the
  object, CONTACT "found" per fingertip and the hand's deepest contact "dist"), evaluated by
  mj_step itself, read from ``sensordata`` and laid out in numpy. Sensors are switched off
  (mjDSBL_SENSOR) for the first 9 of the 10 physics steps, on a model of its own, so that
  they are computed once a control step, on the kinematics that _step.c reads;
- numpy: env.sense and env.observe (the reference definition).

Every native observation is checked against the compiled one (the largest difference is
printed). Run: .venv/bin/python bench/native_sensors.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from mimicgrasp.core import env
from mimicgrasp.core import observation as obs_mod
from mimicgrasp.core.config import SUBSTEPS
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import FINGERS, JOINT_NAMES, N_JOINTS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import rollout
from mimicgrasp.core.scene import Scene, _index, build_spec

sys.path.insert(0, str(Path(__file__).parent))
from server import _Recording  # type: ignore[attr-defined]  # a sibling script

OBJ = ObjectSpec("sphere", 0.75)
S = obs_mod.SLICES
GEOM, XBODY = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_XBODY


def native_scene(hand: HandSpec, obj: ObjectSpec) -> tuple[Scene, dict[str, slice]]:
    """The scene with the sensing declared as sensors; where each reading lies in sensordata."""
    spec = build_spec(hand, obj)
    spans: dict[str, list[str]] = {}

    def add(group: str, name: str, **kw: object) -> None:
        spec.add_sensor(name=name, **kw)
        spans.setdefault(group, []).append(name)

    for j in JOINT_NAMES:
        add(
            "joint_pos",
            f"jp_{j}",
            type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
            objtype=XBODY,
            objname=j,
            reftype=XBODY,
            refname="palm",
        )
    for f in FINGERS:
        tip = f"{f}_tip"
        add(
            "tips",
            f"tip_{f}",
            type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
            objtype=GEOM,
            objname=tip,
            reftype=XBODY,
            refname="palm",
        )
    for f in FINGERS:
        tip = f"{f}_tip"
        add(
            "tip_obj",
            f"to_{f}",
            type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
            objtype=GEOM,
            objname=tip,
            reftype=XBODY,
            refname="object",
        )
    for f in FINGERS:
        kw = {
            "objtype": GEOM,
            "objname": f"{f}_tip",
            "reftype": GEOM,
            "refname": "object",
            "cutoff": env._DISTMAX,
        }
        add("dist", f"gd_{f}", type=mujoco.mjtSensor.mjSENS_GEOMDIST, **kw)
    for f in FINGERS:
        kw = {
            "objtype": GEOM,
            "objname": f"{f}_tip",
            "reftype": GEOM,
            "refname": "object",
            "cutoff": env._DISTMAX,
        }
        add("fromto", f"ft_{f}", type=mujoco.mjtSensor.mjSENS_GEOMFROMTO, **kw)
    for f in FINGERS:
        add(
            "touching",
            f"touch_{f}",
            type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=GEOM,
            objname=f"{f}_tip",
            reftype=GEOM,
            refname="object",
            intprm=[1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND), 0, 1],
        )
    add(
        "pen",
        "deepest",
        type=mujoco.mjtSensor.mjSENS_CONTACT,
        objtype=XBODY,
        objname="palm",
        reftype=GEOM,
        refname="object",
        intprm=[1 << int(mujoco.mjtConDataField.mjCONDATA_DIST), 1, 1],
    )
    m = spec.compile()
    where = {}
    for group, names in spans.items():
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n) for n in names]
        start = m.sensor_adr[ids[0]]
        end = m.sensor_adr[ids[-1]] + m.sensor_dim[ids[-1]]
        where[group] = slice(int(start), int(end))
    return _index(hand, obj, m), where


class Native:
    """One episode's sensing from sensordata (the model is this episode's own copy: the
    sensor switch is written into its options)."""

    def __init__(self, scene: Scene, where: dict[str, slice], state: env.EnvState) -> None:
        self.m = copy.copy(scene.model)
        self.sc, self.where, self.state = scene, where, state
        self.prev = np.zeros(3 * N_JOINTS)
        self.dt = SUBSTEPS * self.m.opt.timestep
        self.sensor_off = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)

    def advance(self, action: np.ndarray, t: int) -> np.ndarray:
        sc, d, m, w = self.sc, self.state.data, self.m, self.where
        d.ctrl[sc.finger_act] = action
        d.ctrl[sc.wrist_act] = self.state.wrist[t + 1]
        m.opt.disableflags |= self.sensor_off
        mujoco.mj_step(m, d, nstep=SUBSTEPS - 1)
        m.opt.disableflags &= ~self.sensor_off
        mujoco.mj_step(m, d)
        sd = d.sensordata
        jp = sd[w["joint_pos"]]
        ft = sd[w["fromto"]].reshape(5, 6)
        rot = d.xmat[sc.palm_body].reshape(3, 3)
        dist = sd[w["dist"]]
        centroid = scene_centroid(sc, sd[w["tip_obj"]].reshape(5, 3))
        out = np.zeros(obs_mod.OBS_SIZE)
        out[S["phase"].start] = (t + 1) / self.state.reference.n_steps
        out[S["scale"].start] = sc.obj.scale
        out[S["tip_distance_sum"].start] = np.maximum(dist, 0.0).sum()
        out[S["centroid_distance"].start] = centroid
        out[S["joint_pos"]] = jp
        out[env._ANGLE_IDX] = d.qpos[sc.dof_qpos]
        out[S["joint_vel"]] = (jp - self.prev) / self.dt
        out[env._RATE_IDX] = d.qvel[sc.dof_qvel]
        out[S["tip_to_surface"]] = ((ft[:, 3:] - ft[:, :3]) @ rot).ravel()
        self.prev = jp.copy()
        self.touching = sd[w["touching"]] > 0.5
        self.penetration = max(0.0, -float(sd[w["pen"]][0]))
        return out


def scene_centroid(sc: Scene, tips_rel_object: np.ndarray) -> float:
    c = sc.tip_mass @ tips_rel_object / sc.tip_mass_sum
    return float(np.sqrt(c @ c))


def measure(rounds: int, policies: Path) -> list[str]:
    rec = _Recording(OnnxPolicy(policies / "default.onnx"))
    rollout(rec, OBJ, seed=0)
    actions = np.asarray(rec.actions)
    scene, where = native_scene(HandSpec(), OBJ)
    times: dict[str, list[float]] = {"compiled (_step.c)": [], "native sensors": [], "numpy (env.sense)": []}
    worst = {"obs": 0.0, "touching": 0, "penetration": 0.0}
    for _ in range(rounds):
        # compiled
        state, _ = env.reset(np.random.default_rng(0), OBJ)
        kernel = state.kernel
        if kernel is None:
            raise RuntimeError("the compiled step is not in use (env.NUMPY_REFERENCE is set)")
        ref_obs, ref_s = [], []
        t0 = time.perf_counter()
        for t, a in enumerate(actions):
            kernel.advance(a, t)
            s, o = kernel.result()
            ref_obs.append(o)
            ref_s.append(s)
        times["compiled (_step.c)"].append(time.perf_counter() - t0)
        # native
        # the same initial state, in the scene with the sensors (same qpos and act layout)
        state, _ = env.reset(np.random.default_rng(0), OBJ)
        d = mujoco.MjData(scene.model)
        d.qpos[:], d.act[:] = state.data.qpos, state.data.act
        mujoco.mj_forward(scene.model, d)
        state.data = d
        nat = Native(scene, where, state)
        nat.prev = state.prev_joint_pos.ravel().copy()
        t0 = time.perf_counter()
        outs = []
        for t, a in enumerate(actions):
            outs.append(nat.advance(a, t))
            worst["touching"] += int(np.sum(nat.touching != ref_s[t].touching))
            worst["penetration"] = max(worst["penetration"], abs(nat.penetration - ref_s[t].penetration))
        times["native sensors"].append(time.perf_counter() - t0)
        worst["obs"] = max(worst["obs"], float(np.max(np.abs(np.array(outs) - np.array(ref_obs)))))
        # numpy
        env.NUMPY_REFERENCE = True
        state, _ = env.reset(np.random.default_rng(0), OBJ)
        env.NUMPY_REFERENCE = False
        t0 = time.perf_counter()
        for a in actions:
            env.step(state, a, reward=False)
        times["numpy (env.sense)"].append(time.perf_counter() - t0)
    base = statistics.median(times["compiled (_step.c)"])
    lines = [f"{len(actions)} control steps x {SUBSTEPS} physics steps, median of {rounds} rounds"]
    for name, ts in times.items():
        med = statistics.median(ts)
        lines.append(f"{name:22s} {med * 1e3:7.2f} ms / episode  {med / base:.2f}x compiled")
    lines.append(
        f"native against compiled: largest observation difference {worst['obs']:.2e}, "
        f"touching flags differing {worst['touching']}, penetration difference {worst['penetration']:.2e} m"
    )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--policies", type=Path, default=Path("policies"))
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; MuJoCo {mujoco.__version__}")
    for line in measure(args.rounds, args.policies):
        print(line)


if __name__ == "__main__":
    main()
