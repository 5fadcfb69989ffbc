"""Grasp-service figures, measured side by side in one run on loopback:

- the physics floor: the same grasp's physics alone (the policy's recorded actions replayed
  open loop: same scene, same physics steps, stepped in C as the served rollout is), no
  policy, no observation, no HTTP;
- p50 latency of a default JSON /grasp on one worker (no cache), alternating with the floor,
  the server and this process on one core;
- cache hits: repeated identical requests per second and their p50 on one process
  (bench/loadgen.py: httpx alone would spend more CPU than the server);
- distinct requests per second with the default rollout threads (one process per container:
  docs/DEPLOY.md), and what 2 processes of bare physics give over 1 on this machine.

With ``--against OTHER``, instead: the p50 of a JSON /grasp through two policy folders, two
servers pinned to one core with their requests alternated (and each one's physics floor), so
that a change of the default policy is measured side by side rather than minutes apart.

With ``--baseline TREE`` (a checkout of another revision, e.g. ``git archive REV | tar -x``),
instead: the cache-hit p50 and the uncached p50 of this tree's server and of TREE's, side by
side, round by round, so that a change of the server is measured against the code before it.

Run: .venv/bin/python bench/server.py [--policies policies] [--against OTHER_FOLDER] [--baseline TREE]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import platform
import socket
import statistics
import subprocess  # starts this project's own server  # nosec B404
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import mujoco
import numpy as np
import orjson

from mimicgrasp.core import env
from mimicgrasp.core.config import SUBSTEPS
from mimicgrasp.core.hand import MAX_DOF_SPEED
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import rollout
from mimicgrasp.core.wrist import wrist_offsets

sys.path.insert(0, str(Path(__file__).parent))
import loadgen  # a sibling script, not a package

BODY = {"object": {"shape": "sphere", "scale": 0.75}}
# Distinct requests in flight at once.
CONNECTIONS = 8


class _Recording:
    """Wraps a policy and keeps its actions, to replay them open loop."""

    def __init__(self, policy: OnnxPolicy) -> None:
        self.policy, self.actions = policy, []  # type: ignore[var-annotated]
        self.layout = policy.layout  # the observation the rollout gives it

    def reset(self) -> None:
        self.actions.clear()

    def act(self, obs: np.ndarray) -> np.ndarray:
        a = self.policy.act(obs)
        self.actions.append(np.clip(a, -MAX_DOF_SPEED, MAX_DOF_SPEED))
        return a


class PhysicsFloor:
    """The physics of the benchmarked grasp alone: the default policy's own actions for the
    request's seed replayed open loop (same scene, same 180 x SUBSTEPS mj_step), no policy, no
    observation, no HTTP."""

    def __init__(self, policies: Path, seed: int = 0) -> None:
        self.rec = _Recording(OnnxPolicy(policies / "default.onnx"))
        self.obj = ObjectSpec(BODY["object"]["shape"], BODY["object"]["scale"])  # type: ignore[index]
        self.seed = seed
        rollout(self.rec, self.obj, seed=seed)
        self.ref = load_default_reference()

    def once(self) -> float:
        state, _ = env.reset(np.random.default_rng(self.seed), self.obj)
        if state.kernel is not None:
            # Stepped in C, exactly as the served rollout steps it (env.Kernel.advance):
            # mujoco.mj_step through the Python binding costs some 10% more for the same
            # physics, which would flatter the ratio.
            actions = np.asarray(self.rec.actions)
            t0 = time.perf_counter()
            state.kernel.replay(actions)
            return time.perf_counter() - t0
        m, d = state.scene.model, state.data
        wrist = wrist_offsets(self.ref.timeline, self.ref.n_steps)
        t0 = time.perf_counter()
        for t, action in enumerate(self.rec.actions):
            d.ctrl[state.scene.finger_act] = action
            d.ctrl[state.scene.wrist_act] = wrist[t + 1]
            mujoco.mj_step(m, d, nstep=SUBSTEPS)
        return time.perf_counter() - t0


def _floor_rate(args: tuple[Path, int]) -> float:
    """Bare-physics episodes per second in this process (a pool worker)."""
    policies, episodes = args
    floor = PhysicsFloor(policies)
    t0 = time.perf_counter()
    for _ in range(episodes):
        floor.once()
    return episodes / (time.perf_counter() - t0)


def physics_scaling(policies: Path, episodes: int = 30) -> float:
    """What 2 processes of bare physics give over 1 on this machine: the ceiling of any
    2-worker figure here (shared caches, memory and the hypervisor's cores)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        one = pool.map(_floor_rate, [(policies, episodes)])[0]
    with ctx.Pool(2) as pool:
        two = sum(pool.map(_floor_rate, [(policies, episodes)] * 2))
    return two / one


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def server(
    policies: Path,
    concurrency: int | None = None,
    cache: bool = True,
    core: int | None = None,
    tree: Path | None = None,
) -> Iterator[str]:
    """A server process until the block ends; ``core``: pinned to that CPU; ``tree``: the
    server of another source tree (its server/, core/ and client/ first on the path)."""
    port = _port()
    env_vars = {
        **os.environ,
        "MIMICGRASP_MAX_QUEUE": "64",
        "MIMICGRASP_CACHE_BYTES": str(256 << 20 if cache else 0),
        "MIMICGRASP_CACHE_ENTRIES": "4096" if cache else "0",  # (the name before the byte bound)
    }
    if tree is not None:
        env_vars["PYTHONPATH"] = os.pathsep.join(str(tree / part) for part in ("server", "core", "client"))
    if concurrency is not None:
        env_vars["MIMICGRASP_MAX_CONCURRENCY"] = str(concurrency)
    cmd = [sys.executable, "-m", "mimicgrasp.server.cli", "--port", str(port)]
    if core is not None:
        cmd = ["taskset", "--cpu-list", str(core), *cmd]
    proc = subprocess.Popen(  # sys.executable and our own module, no shell  # nosec B603 B607
        [*cmd, "--policies", str(policies.resolve())],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env_vars,
        cwd=tree or None,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(150):
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def latency(base: str, floor: PhysicsFloor, n: int, core: int) -> tuple[float, float]:
    """p50 of a JSON /grasp (seed ``floor.seed``, against a server without a cache, so every
    one is a rollout) and p50 of the physics floor, sampled alternately so that both see
    the same machine (these 2 shared cores drift by tens of percent over a minute), on the
    same core: the server is pinned to ``core`` and so is this process while it measures
    (the client waits while the server computes, so the two never run at once)."""
    return _alternate([(base, floor)], n, core)[0]


def _alternate(servers: list[tuple[str, PhysicsFloor]], n: int, core: int) -> list[tuple[float, float]]:
    """For each (server, floor), round by round: the floor once, then one request; this
    process pinned to ``core`` meanwhile. Returns (p50 served, p50 floor) per server."""
    body = {**BODY, "seed": servers[0][1].seed}
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {core})
    clients = [httpx.Client(base_url=base, timeout=60) for base, _ in servers]
    served: list[list[float]] = [[] for _ in servers]
    physics: list[list[float]] = [[] for _ in servers]
    try:
        for c in clients:
            c.post("/grasp", json=body).raise_for_status()  # warm-up
        for _ in range(n):
            for k, (c, (_, floor)) in enumerate(zip(clients, servers, strict=True)):
                physics[k].append(floor.once())
                t0 = time.perf_counter()
                r = c.post("/grasp", json=body)
                served[k].append(time.perf_counter() - t0)
                r.raise_for_status()
    finally:
        os.sched_setaffinity(0, allowed)
        for c in clients:
            c.close()
    return [(statistics.median(s), statistics.median(p)) for s, p in zip(served, physics, strict=True)]


def throughput(
    base: str | list[str], bodies: list[dict[str, object]], concurrency: int, keep_alive: bool = True
) -> float:
    """Requests per second; any non-200 or lost answer fails the run. Several bases: a new
    connection per request, to the one with the fewest in flight (loadgen.run_balanced)."""
    reqs = [loadgen.post_json("/grasp", orjson.dumps(b)) for b in bodies]
    if isinstance(base, list):
        res = asyncio.run(loadgen.run_balanced(base, reqs, concurrency))
    else:
        res = asyncio.run(loadgen.run(base, reqs, concurrency, keep_alive=keep_alive))
    if res.errors or res.statuses() != {200: len(bodies)}:
        raise RuntimeError(f"load run failed: {res.statuses()} {res.errors[:3]}")
    return res.rate


def hits(base: str, n: int, connections: int = 16) -> tuple[float, float]:
    """(requests per second, p50 seconds) of ``n`` repeats of one cached request."""
    reqs = [loadgen.post_json("/grasp", orjson.dumps(BODY))] * n
    res = asyncio.run(loadgen.run(base, reqs, connections))
    if res.errors or res.statuses() != {200: n}:
        raise RuntimeError(f"load run failed: {res.statuses()} {res.errors[:3]}")
    return res.rate, statistics.median(r.seconds for r in res.responses)


def measure(policies: Path, requests: int, n_hits: int) -> dict[str, float]:
    """Every service figure, side by side in one run."""
    floor = PhysicsFloor(policies)
    out: dict[str, float] = {}
    with server(policies) as base:
        throughput(base, [BODY], 1)  # fill the cache
        out["hits"], out["hit_p50"] = hits(base, n_hits)
        bodies = [{**BODY, "seed": 1000 + k} for k in range(requests)]
        out["one_default"] = throughput(base, bodies, CONNECTIONS, False)
    core = min(os.sched_getaffinity(0))
    with server(policies, concurrency=1, cache=False, core=core) as pinned:
        out["p50"], out["floor"] = latency(pinned, floor, requests, core)
    out["physics_scaling"] = physics_scaling(policies)
    return out


def baseline(policies: Path, tree: Path, requests: int, n_hits: int, rounds: int = 5) -> list[str]:
    """Cache-hit p50 and uncached p50 of this tree's server and ``tree``'s, round by round
    (hits: both servers unpinned, one after the other each round; uncached: both pinned to
    one core with this process, requests alternated)."""
    core = min(os.sched_getaffinity(0))
    p50: dict[str, list[float]] = {"this": [], "base": []}
    rate: dict[str, list[float]] = {"this": [], "base": []}
    one: dict[str, list[float]] = {"this": [], "base": []}
    with server(policies, tree=tree) as b_hot, server(policies) as t_hot:
        for base in (b_hot, t_hot):
            throughput(base, [BODY], 1)  # fill the cache
            hits(base, n_hits // 4)  # warm up
        for _ in range(rounds):
            for name, base in (("base", b_hot), ("this", t_hot)):
                r, p = hits(base, n_hits)
                rate[name].append(r)
                p50[name].append(p)
                one[name].append(hits(base, n_hits // 4, connections=1)[1])
    with (
        server(policies, concurrency=1, cache=False, core=core, tree=tree) as b_cold,
        server(policies, concurrency=1, cache=False, core=core) as t_cold,
    ):
        floor = PhysicsFloor(policies)
        (cold_b, _), (cold_t, _) = _alternate([(b_cold, floor), (t_cold, floor)], requests, core)
    hit_b, hit_t = statistics.median(p50["base"]), statistics.median(p50["this"])
    rate_b, rate_t = statistics.median(rate["base"]), statistics.median(rate["this"])
    one_b, one_t = statistics.median(one["base"]), statistics.median(one["this"])
    return [
        f"baseline: {tree}; this: the working tree ({rounds} rounds of {n_hits} hits at 16 connections"
        f" and {n_hits // 4} at 1, each)",
        f"cache hit p50, 1 connection: baseline {one_b * 1e3:.3f} ms, this {one_t * 1e3:.3f} ms"
        f" = {one_t / one_b:.3f}x",
        f"cache hit p50, 16 connections: baseline {hit_b * 1e3:.3f} ms, this {hit_t * 1e3:.3f} ms"
        f" = {hit_t / hit_b:.3f}x",
        f"cache hits/s: baseline {rate_b:.0f}, this {rate_t:.0f} = {rate_t / rate_b:.3f}x",
        f"uncached p50 (one core, alternated, {requests} each): baseline {cold_b * 1e3:.1f} ms, "
        f"this {cold_t * 1e3:.1f} ms = {cold_t / cold_b:.3f}x",
        f"this tree: uncached p50 / cache-hit p50 (1 connection) = {cold_t / one_t:.0f}x",
    ]


def against(policies: Path, other: Path, n: int) -> list[str]:
    """p50 of the same JSON /grasp through ``other``'s default and ``policies``' default, their
    two servers and this process on one core, requests and floors alternated."""
    core = min(os.sched_getaffinity(0))
    with (
        server(other, concurrency=1, cache=False, core=core) as base_other,
        server(policies, concurrency=1, cache=False, core=core) as base_policies,
    ):
        pairs = [(base_other, PhysicsFloor(other)), (base_policies, PhysicsFloor(policies))]
        (p50_other, floor_other), (p50, floor) = _alternate(pairs, n, core)
    lines = [
        f"p50 of JSON /grasp through {p}/default.onnx: {t * 1e3:.1f} ms,"
        f" {t / f:.2f}x its physics floor ({f * 1e3:.1f} ms)"
        for p, t, f in ((other, p50_other, floor_other), (policies, p50, floor))
    ]
    return [*lines, f"{policies} over {other}: {p50 / p50_other:.3f}x ({n} requests each, alternated)"]


def report(f: dict[str, float]) -> list[str]:
    return [
        f"physics floor (one episode, no policy/observation/HTTP, stepped "
        f"{'in C as the served rollout' if env.kernel_available() else 'by mujoco.mj_step'}),"
        f" p50: {f['floor'] * 1e3:.1f} ms",
        f"p50 latency of JSON /grasp, one rollout thread (server and floor on one core): "
        f"{f['p50'] * 1e3:.1f} ms = {f['p50'] / f['floor']:.2f}x the physics floor",
        f"cache hits, 16 connections: {f['hits']:.0f} req/s, p50 {f['hit_p50'] * 1e3:.2f} ms",
        f"distinct requests with the default {os.cpu_count()} rollout threads: {f['one_default']:.2f} req/s",
        f"bare physics, 2 processes over 1 (this machine's ceiling for 2 replicas over 1): "
        f"{f['physics_scaling']:.2f}x",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=Path, default=Path("policies"))
    ap.add_argument("--requests", type=int, default=40)
    ap.add_argument("--hits", type=int, default=5000)
    ap.add_argument("--against", type=Path, help="another policies folder: compare the two defaults' p50")
    ap.add_argument("--baseline", type=Path, help="another source tree: compare its server's p50s")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores")
    if args.baseline:
        for line in baseline(args.policies, args.baseline, args.requests, args.hits):
            print(line)
        return
    if args.against:
        for line in against(args.policies, args.against, args.requests):
            print(line)
        return
    for line in report(measure(args.policies, args.requests, args.hits)):
        print(line)


if __name__ == "__main__":
    main()
