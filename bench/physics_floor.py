"""A served grasp against the lean capsule-hand floor, and grasps per second per core.

- the floor: bench/lean_hand_floor.xml (a palm fixed in space, 20 hinge joints with position
  servos, capsules, a free ball and a floor, at the same 2 ms step), mj_step from Python
  after 500 warm-up steps from its initial state, for the grasp's simulated duration;
- p50 of an uncached JSON /grasp on one worker (bench/server.py's server, pinned to one
  core with this process), sampled alternately with the floor, and the same ratio in CPU time
  (the server process's, from /proc, against the floor's thread time: on shared cores the
  wall-clock ratio moves with the neighbours' load); with ``--before DIR``, a
  server running the code of DIR (e.g. ``git archive main | tar -x -C DIR``) too, its
  requests alternated with the others, so that the ratios before and after are side by side;
- grasps per second of rollout.rollout_many in one process with 1 thread and with one
  thread per core, and that per core.

Run: .venv/bin/python bench/physics_floor.py [--requests 30] [--before /tmp/base]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import httpx
import mujoco

from mimicgrasp.core.config import SUBSTEPS, TIMESTEP_S
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.parallel import available_cores, one_blas_thread
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import RolloutJob, rollout_many

sys.path.insert(0, str(Path(__file__).parent))
import server as served  # a sibling script: its server process

LEAN_FLOOR = Path(__file__).parent / "lean_hand_floor.xml"
BODY = {"object": {"shape": "sphere", "scale": 0.75}, "seed": 0}


def lean_floor(duration_s: float) -> tuple[float, float]:
    """Wall and CPU seconds of the lean hand's mj_step for ``duration_s`` simulated, after
    500 warm-up steps from its initial state."""
    m = mujoco.MjModel.from_xml_path(str(LEAN_FLOOR))
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d, nstep=500)
    n = round(duration_s / m.opt.timestep)
    t0, c0 = time.perf_counter(), time.thread_time()
    mujoco.mj_step(m, d, nstep=n)
    return time.perf_counter() - t0, time.thread_time() - c0


def server_cpu(port: int) -> float:
    """CPU seconds so far of the server listening on ``port`` and its child processes
    (Linux /proc): what a request costs even when other processes share the core."""
    procs = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        with contextlib.suppress(OSError):
            stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            procs[int(pid)] = (int(stat[1]), int(stat[11]) + int(stat[12]), cmd)
    roots = {
        p for p, (_, _, cmd) in procs.items() if b"mimicgrasp.server.cli" in cmd and str(port).encode() in cmd
    }
    tree, grew = set(roots), True
    while grew:
        more = {p for p, (ppid, _, _) in procs.items() if ppid in tree} - tree
        grew, tree = bool(more), tree | more
    if not roots:
        raise RuntimeError(f"no server process found on port {port}")
    return sum(procs[p][1] for p in tree) / os.sysconf("SC_CLK_TCK")


def latency(
    policies: Path, requests: int, before: Path | None
) -> dict[str, tuple[float, float, float, float]]:
    """Per server: p50 of /grasp and of the floor sampled just before each request (wall
    seconds), and the mean CPU seconds of one request (the server's) and of one floor."""
    ref = load_default_reference()
    duration = ref.n_steps * SUBSTEPS * TIMESTEP_S
    core = min(os.sched_getaffinity(0))
    trees = {"after": None} if before is None else {"before": before, "after": None}
    with contextlib.ExitStack() as stack:
        bases = {}
        for name, tree in trees.items():
            served_policies = policies if tree is None else tree / "policies"  # each its own
            bases[name] = stack.enter_context(
                served.server(served_policies, concurrency=1, cache=False, core=core, tree=tree)
            )
        allowed = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {core})
        clients = {k: stack.enter_context(httpx.Client(base_url=b, timeout=60)) for k, b in bases.items()}
        try:
            for c in clients.values():
                c.post("/grasp", json=BODY).raise_for_status()  # warm-up
            times: dict[str, tuple[list[float], list[float], list[float]]] = {
                k: ([], [], []) for k in clients
            }
            ports = {k: int(b.rsplit(":", 1)[1]) for k, b in bases.items()}
            cpu0 = {k: server_cpu(p) for k, p in ports.items()}
            for _ in range(requests):
                for name, c in clients.items():
                    wall, floor_cpu = lean_floor(duration)
                    times[name][1].append(wall)
                    times[name][2].append(floor_cpu)
                    t0 = time.perf_counter()
                    r = c.post("/grasp", json=BODY)
                    times[name][0].append(time.perf_counter() - t0)
                    r.raise_for_status()
            per_request = {k: (server_cpu(p) - cpu0[k]) / requests for k, p in ports.items()}
        finally:
            os.sched_setaffinity(0, allowed)
    return {
        k: (statistics.median(g), statistics.median(f), per_request[k], statistics.mean(fc))
        for k, (g, f, fc) in times.items()
    }


def grasps_per_second(policies: Path, threads: int, n: int = 16) -> float:
    policy = OnnxPolicy(policies / "default.onnx")
    jobs = [RolloutJob(ObjectSpec("sphere", 0.75), seed=k, reward=False) for k in range(n)]
    rollout_many(lambda: policy, jobs[:threads], threads)  # scenes compiled, threads warm
    t0 = time.perf_counter()
    rollout_many(lambda: policy, jobs, threads)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=Path, default=Path("policies").resolve())
    ap.add_argument("--requests", type=int, default=30)
    ap.add_argument("--before", type=Path, help="a tree with the earlier code, served side by side")
    args = ap.parse_args()
    one_blas_thread()  # as the server does: idle BLAS threads would spin on the rollout cores
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; MuJoCo {mujoco.__version__}")
    for name, (grasp, floor, grasp_cpu, floor_cpu) in latency(
        args.policies, args.requests, args.before
    ).items():
        print(
            f"{name}: p50 uncached JSON /grasp, 1 worker: {grasp * 1e3:.1f} ms; lean floor"
            f" {floor * 1e3:.1f} ms; ratio {grasp / floor:.2f}x. CPU per request"
            f" {grasp_cpu * 1e3:.1f} ms (the server's), per floor {floor_cpu * 1e3:.1f} ms:"
            f" {grasp_cpu / floor_cpu:.2f}x"
        )
    cores = available_cores()
    one = grasps_per_second(args.policies, 1)
    many = grasps_per_second(args.policies, cores)
    print(
        f"rollout_many: 1 thread {one:.1f} grasps/s; {cores} threads {many:.1f} grasps/s"
        f" = {many / one:.2f}x, {many / cores:.1f} grasps/s per core"
    )


if __name__ == "__main__":
    main()
