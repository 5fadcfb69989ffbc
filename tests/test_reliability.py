"""Reliability under bad input, load and faults, against the real server (uvicorn on
loopback) with the exported test policy. Every loop is bounded in count and time.
docs/RELIABILITY.md says what each test proves and how the longer runs are started."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import orjson
import pytest
import torch
from fastapi.testclient import TestClient

from bench import loadgen
from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings
from mimicgrasp.trainer.config import PRESETS
from mimicgrasp.trainer.export import export_onnx
from mimicgrasp.trainer.train import build_model

from .conftest import metric_value, starve_arena
from .test_server import policy_dir  # noqa: F401  (fixture: default.onnx + broken.onnx)
from .test_server_uvicorn import running_server, start_server

GRASP = {"object": {"shape": "sphere", "scale": 0.7}}


def _post(body: object, *headers: tuple[str, str]) -> loadgen.Request:
    raw = body if isinstance(body, bytes) else orjson.dumps(body)
    return loadgen.post_json("/grasp", raw, *headers)


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


# -- bad input ---------------------------------------------------------------------------


def test_schemathesis_all_checks_find_nothing(policy_dir: Path) -> None:  # noqa: F811
    """The server against its own OpenAPI document, every check (bounded; `make fuzz` runs
    a longer one)."""
    with running_server(policy_dir) as base:
        cmd = [str(Path(sys.executable).parent / "schemathesis"), "run", f"{base}/openapi.json"]
        opts = ["--checks", "all", "--max-examples", "12", "--seed", "7", "--no-color"]
        run = subprocess.run([*cmd, *opts], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "passed" in run.stdout and "failures" not in run.stdout.lower(), run.stdout[-2000:]


# -- load and faults ---------------------------------------------------------------------


def test_overload_at_four_times_capacity(policy_dir: Path) -> None:  # noqa: F811
    """Capacity 2 (1 running + 1 queued), 8 at once: 503 + Retry-After for the rest, fast;
    in flight never above 1; every answer complete."""
    env = {"MIMICGRASP_MAX_CONCURRENCY": "1", "MIMICGRASP_MAX_QUEUE": "1", "MIMICGRASP_CACHE_BYTES": "0"}
    with running_server(policy_dir, env=env) as base:
        reqs = [_post({**GRASP, "seed": 100 + k}) for k in range(8)]
        res = asyncio.run(loadgen.run(base, reqs, concurrency=8, timeout=60))
        metrics = httpx.get(f"{base}/metrics", timeout=5).text
    assert not res.errors and len(res.responses) == 8
    codes = res.statuses()
    assert set(codes) <= {200, 503} and codes.get(200, 0) >= 2 and codes.get(503, 0) >= 1, codes
    for r in res.responses:
        if r.status == 503:
            assert r.headers["retry-after"] == "1" and r.seconds < 0.1, r.seconds
            assert orjson.loads(r.body)["status"] == 503
        else:
            assert len(orjson.loads(r.body)["frames"]["dof"]) == 109
    assert metric_value(metrics, "mimicgrasp_rollouts_in_flight_peak") <= 1.0
    assert metric_value(metrics, "mimicgrasp_rejections_total") == codes[503]


def _soak_requests(rng: np.random.Generator, n: int, distinct_from: int) -> list[tuple[loadgen.Request, int]]:
    """A mix of what a deployment sees, each with the status it must get."""
    cached = [{**GRASP, "seed": s} for s in range(4)]
    kinds: list[tuple[loadgen.Request, int]] = []
    for k in range(n):
        u = rng.uniform()
        if u < 0.55:
            kinds.append((_post(cached[k % 4]), 200))
        elif u < 0.65:
            kinds.append((_post(cached[k % 4], ("Accept", "model/gltf-binary")), 200))
        elif u < 0.72:
            kinds.append((loadgen.Request("GET", "/grasp?shape=cube&scale=0.6&seed=1"), 200))
        elif u < 0.80:  # a different bad value every time: error paths must not keep anything
            kinds.append((_post({"object": {"shape": "sphere", "scale": 2.0 + k}}), 422))
        elif u < 0.84:
            kinds.append((_post({**GRASP, "policy": f"nope-{k}"}), 404))
        elif u < 0.87:
            kinds.append((_post(b'{"object": {"shape": "cube", "scale": NaN}}'), 422))
        elif u < 0.885:
            kinds.append((loadgen.Request("POST", "/grasp", b"x" * 20_000), 413))
        elif u < 0.90:
            kinds.append(
                (loadgen.Request("POST", "/grasp", b"shape=cube", (("Content-Type", "text/plain"),)), 415)
            )
        elif u < 0.995:
            path = ("/healthz", "/readyz", "/policies", "/metrics")[k % 4]
            kinds.append((loadgen.Request("GET", path), 200))
        else:  # a fresh rollout now and then: the LRU keeps evicting
            kinds.append((_post({**GRASP, "seed": distinct_from + k}), 200))
    return kinds


def test_soak_5000_requests_memory_flat(policy_dir: Path) -> None:  # noqa: F811
    """5,000 mixed requests after a warm-up that fills every bounded cache: no response lost
    or wrong, resident memory grows by less than 10%."""
    env = {"MIMICGRASP_CACHE_BYTES": str(16 * 300_000), "MIMICGRASP_MAX_QUEUE": "64"}
    proc, base = start_server(policy_dir, env=env)
    try:
        warm = [_post({**GRASP, "seed": 1000 + k}) for k in range(24)]  # > 16 entries: eviction
        warm_mix = _soak_requests(np.random.default_rng(0), 2000, 2000)
        res = asyncio.run(loadgen.run(base, warm + [r for r, _ in warm_mix], 8))
        assert not res.errors, res.errors[:3]
        before = _rss_kib(proc.pid)
        mix = _soak_requests(np.random.default_rng(1), 5000, 3000)
        t0 = time.monotonic()
        res = asyncio.run(loadgen.run(base, [r for r, _ in mix], 8))
        elapsed = time.monotonic() - t0
        after = _rss_kib(proc.pid)
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    assert not res.errors and len(res.responses) == 5000, res.errors[:3]
    pairs = enumerate(zip(res.responses, (want for _, want in mix), strict=True))
    wrong = [(k, r.status, want) for k, (r, want) in pairs if r.status != want]
    assert not wrong, wrong[:5]
    growth = (after - before) / before
    print(f"soak: 5000 requests in {elapsed:.1f} s, RSS {before} -> {after} KiB ({growth:+.1%})")
    assert growth < 0.10, (before, after)


# -- a misbehaving policy or simulation --------------------------------------------------


@pytest.fixture(scope="module")
def nan_policy_dir(policy_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:  # noqa: F811
    """The test policy, plus one whose weights are NaN (it loads: the file is well formed)."""
    folder = tmp_path_factory.mktemp("nan-policies")
    (folder / "default.onnx").write_bytes((policy_dir / "default.onnx").read_bytes())
    model = build_model(PRESETS["smoke"][1])
    with torch.no_grad():
        for p in model.actor.parameters():
            p.fill_(float("nan"))
    export_onnx(model, folder / "nan.onnx", {"name": "nan", "version": "test"})
    return folder


@pytest.fixture()
def nan_client(nan_policy_dir: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(policies=nan_policy_dir))) as c:
        yield c


def test_a_policy_answering_nan_is_a_500_problem_not_a_client_error(nan_client: TestClient) -> None:
    r = nan_client.post("/grasp", json={**GRASP, "policy": "nan"})
    assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
    assert "nan" in r.json()["detail"] and "non-finite" in r.json()["detail"]
    assert nan_client.post("/grasp", json=GRASP).status_code == 200  # the others serve


def test_a_diverging_simulation_is_a_domain_error_never_a_200(
    nan_client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mimicgrasp.core import env

    real_step = env.step

    def diverging(state: env.EnvState, action: np.ndarray, **kw: bool) -> env.StepResult:
        if state.t == 60:  # blow the state up the way a broken integration does
            state.data.qvel[:] = 1e9
            env._check_divergence(state.data, state.t, env._bad_state_warnings(state.data))
        return real_step(state, action, **kw)

    monkeypatch.setattr(env, "step", diverging)
    r = nan_client.post("/grasp", json={**GRASP, "seed": 99})
    assert r.status_code == 500 and r.json()["title"] == "Simulation diverged"
    assert "control step 61" in r.json()["detail"]


def test_a_mujoco_fatal_error_is_a_500_problem_and_the_worker_serves_on(
    nan_client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mimicgrasp.core.objects import ObjectSpec

    starve_arena(monkeypatch, ObjectSpec("sphere", 0.75))
    r = nan_client.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.75}, "seed": 98})
    assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["title"] == "Simulation error" and "mj_stackAlloc" in r.json()["detail"]
    assert nan_client.post("/grasp", json={**GRASP, "seed": 98}).status_code == 200
