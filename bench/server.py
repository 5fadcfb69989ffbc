"""Grasp-service figures, measured side by side in one run on loopback:

- the physics floor: the same grasp's physics alone (the policy's recorded actions replayed
  open loop: same scene, same physics steps), no policy, no observation, no HTTP;
- p50 latency of a default JSON /grasp on one worker (distinct seeds: no cache);
- cache hits: repeated identical requests per second on one worker;
- distinct requests: throughput of 2 workers over 1.

Run: .venv/bin/python bench/server.py [--policies policies]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import mujoco
import numpy as np

from mimicgrasp.core import env
from mimicgrasp.core.config import SUBSTEPS
from mimicgrasp.core.hand import MAX_DOF_SPEED
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import rollout
from mimicgrasp.core.wrist import wrist_offset

BODY = {"object": {"shape": "sphere", "scale": 0.75}}


class _Recording:
    """Wraps a policy and keeps its actions, to replay them open loop."""

    def __init__(self, policy: OnnxPolicy) -> None:
        self.policy, self.actions = policy, []  # type: ignore[var-annotated]

    def reset(self) -> None:
        self.actions.clear()

    def act(self, obs: np.ndarray) -> np.ndarray:
        a = self.policy.act(obs)
        self.actions.append(np.clip(a, -MAX_DOF_SPEED, MAX_DOF_SPEED))
        return a


def physics_floor(policies: Path, repeats: int = 10) -> float:
    """Seconds for the physics of the benchmarked grasp alone: the default policy's own
    actions replayed open loop (same scene, same 180 x 10 mj_step), no policy, no
    observation, no HTTP."""
    rec = _Recording(OnnxPolicy(policies / "default.onnx"))
    obj = ObjectSpec(BODY["object"]["shape"], BODY["object"]["scale"])  # type: ignore[index]
    rollout(rec, obj, seed=0)
    ref = load_default_reference()
    times = []
    for _ in range(repeats):
        state, _ = env.reset(np.random.default_rng(0), obj)
        m, d = state.scene.model, state.data
        t0 = time.perf_counter()
        for t, action in enumerate(rec.actions):
            d.ctrl[state.scene.finger_act] = action
            d.ctrl[state.scene.wrist_act] = wrist_offset((t + 1) / ref.n_steps, ref.timeline)
            mujoco.mj_step(m, d, nstep=SUBSTEPS)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def server(policies: Path, workers: int) -> Iterator[str]:
    port = _port()
    env_vars = {**os.environ, "MIMICGRASP_MAX_QUEUE": "64", "MIMICGRASP_CACHE_ENTRIES": "4096"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mimicgrasp.server.cli",
            "--port",
            str(port),
            "--workers",
            str(workers),
            "--policies",
            str(policies),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env_vars,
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


def latency(base: str, n: int) -> float:
    with httpx.Client(base_url=base, timeout=60) as c:
        c.post("/grasp", json={**BODY, "seed": 10_000})  # warm-up
        ts = []
        for k in range(n):
            t0 = time.perf_counter()
            r = c.post("/grasp", json={**BODY, "seed": k})
            ts.append(time.perf_counter() - t0)
            r.raise_for_status()
    return statistics.median(ts)


async def _load(base: str, bodies: list[dict[str, object]], concurrency: int) -> float:
    sem = asyncio.Semaphore(concurrency)
    limits = httpx.Limits(max_connections=concurrency)
    async with httpx.AsyncClient(base_url=base, timeout=120, limits=limits) as c:

        async def one(body: dict[str, object]) -> None:
            async with sem:
                (await c.post("/grasp", json=body)).raise_for_status()

        t0 = time.perf_counter()
        await asyncio.gather(*(one(b) for b in bodies))
        return len(bodies) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=Path, default=Path("policies"))
    ap.add_argument("--requests", type=int, default=40)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores")
    floor = physics_floor(args.policies)
    with server(args.policies, 1) as base:
        p50 = latency(base, args.requests)
        asyncio.run(_load(base, [BODY], 1))  # fill the cache
        hits = asyncio.run(_load(base, [BODY] * 3000, 16))
        one = asyncio.run(_load(base, [{**BODY, "seed": 1000 + k} for k in range(args.requests)], 4))
    with server(args.policies, 2) as base:
        latency(base, 2)
        two = asyncio.run(_load(base, [{**BODY, "seed": 2000 + k} for k in range(args.requests)], 4))
    print(f"physics floor (one episode, no policy/observation/HTTP): {floor * 1e3:.1f} ms")
    print(f"p50 latency of JSON /grasp, 1 worker: {p50 * 1e3:.1f} ms = {p50 / floor:.2f}x the physics floor")
    print(f"cache hits, 1 worker, 16 concurrent: {hits:.0f} req/s")
    print(f"distinct requests: 1 worker {one:.2f} req/s, 2 workers {two:.2f} req/s = {two / one:.2f}x")


if __name__ == "__main__":
    main()
