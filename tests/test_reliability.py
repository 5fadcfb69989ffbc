"""Reliability under bad input, load and faults, against the real server (uvicorn on
loopback) with the exported test policy. Every loop is bounded in count and time.
docs/RELIABILITY.md says what each test proves and how the longer runs are started."""

from __future__ import annotations

import asyncio
import hashlib
import logging
import os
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


def test_schemathesis_all_checks_find_nothing(policy_dir: Path) -> None:
    """The server against its own OpenAPI document, every check (bounded; `make fuzz` runs
    a longer one)."""
    with running_server(policy_dir) as base:
        cmd = [str(Path(sys.executable).parent / "schemathesis"), "run", f"{base}/openapi.json"]
        opts = ["--checks", "all", "--max-examples", "12", "--seed", "7", "--no-color"]
        run = subprocess.run([*cmd, *opts], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "passed" in run.stdout and "failures" not in run.stdout.lower(), run.stdout[-2000:]


# -- load and faults ---------------------------------------------------------------------


def test_overload_at_four_times_capacity(policy_dir: Path) -> None:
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


def test_soak_5000_requests_memory_flat(policy_dir: Path) -> None:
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
def nan_policy_dir(policy_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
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

    real_run = env.run

    def diverging_run(state: env.EnvState, net: object, n: int, **kw: bool) -> int:
        if state.t == 60:  # the compiled loop takes 10 steps at a time: the same moment
            state.data.qvel[:] = 1e9
        return real_run(state, net, n, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(env, "step", diverging)
    monkeypatch.setattr(env, "run", diverging_run)
    r = nan_client.post("/grasp", json={**GRASP, "seed": 99})
    assert r.status_code == 500 and r.json()["title"] == "Simulation diverged"
    assert "control step 61" in r.json()["detail"]


def test_a_mujoco_fatal_error_is_a_500_problem_and_the_worker_serves_on(
    nan_client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mimicgrasp.core.objects import ObjectSpec

    starve_arena(monkeypatch, ObjectSpec("sphere", 0.75))
    body = {"object": {"shape": "sphere", "scale": 0.75}, "seed": 98, "attempts": 1}
    r = nan_client.post("/grasp", json=body)
    assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["title"] == "Simulation error" and "mj_stackAlloc" in r.json()["detail"]
    assert nan_client.post("/grasp", json={**GRASP, "seed": 98}).status_code == 200
    # With the physics check, the planner's next approach (its scene not starved) answers.
    checked = nan_client.post("/grasp", json={**body, "attempts": 2})
    assert checked.status_code == 200, checked.text
    assert checked.json()["approach"]["kind"] == "side" and len(checked.json()["candidates"]) == 1


def test_a_diverged_rollout_says_do_not_retry(
    nan_client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A 500 from the domain table is a pure function of the request: x-should-retry: false
    (the SDK does not retry it); a 503 keeps Retry-After and no such header."""
    from mimicgrasp.core import env
    from mimicgrasp.core.errors import SimulationDiverged

    def diverged(*args: object, **kw: object) -> env.StepResult:
        raise SimulationDiverged("qvel past the bound at control step 3")

    monkeypatch.setattr(env, "step", diverged)
    monkeypatch.setattr(env, "run", diverged)
    r = nan_client.post("/grasp", json={**GRASP, "seed": 97})
    assert r.status_code == 500 and r.headers["x-should-retry"] == "false"
    assert r.json()["title"] == "Simulation diverged"
    nan = nan_client.post("/grasp", json={**GRASP, "policy": "nan", "seed": 97})
    assert nan.status_code == 500 and nan.headers["x-should-retry"] == "false"


# -- policies on disk ------------------------------------------------------------------------


def test_unreadable_cards_refuse_their_policy_and_never_block(
    policy_dir: Path,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A card that is not UTF-8, a directory or a FIFO (nobody writes to it): that policy is
    refused with a log line naming it, the others load, and loading never waits on a file."""
    import threading

    from mimicgrasp.server.service import PolicyRegistry

    for name in ("good", "latin", "folder", "fifo"):
        for suffix in (".onnx", ".onnx.sha256"):
            (tmp_path / f"{name}{suffix}").write_bytes((policy_dir / f"default{suffix}").read_bytes())
    (tmp_path / "good.md").write_text("# good\n")
    (tmp_path / "latin.md").write_bytes("# caf\xe9\n".encode("latin-1"))
    (tmp_path / "folder.md").mkdir()
    os.mkfifo(tmp_path / "fifo.md")
    found: list[PolicyRegistry] = []
    loader = threading.Thread(target=lambda: found.append(PolicyRegistry(tmp_path)), daemon=True)
    with caplog.at_level(logging.INFO, logger="mimicgrasp.server"):
        loader.start()
        loader.join(timeout=30)
    assert not loader.is_alive(), "loading blocked on a card"
    registry = found[0]
    assert sorted(registry.policies) == ["good"] and registry.policies["good"].card == "# good\n"
    assert sorted(registry.refused) == ["fifo", "folder", "latin"]
    assert "not UTF-8" in registry.refused["latin"] and "not a regular file" in registry.refused["fifo"]
    for name in ("latin", "folder", "fifo"):
        assert f"policy {name}.onnx refused" in caplog.text


def test_corrupted_weights_are_refused_by_their_recorded_digest(
    policy_dir: Path,
    tmp_path: Path,
) -> None:
    """4 KiB overwritten in the middle of a policy: the file may still parse, but its sha256
    no longer matches the one the exporter recorded beside it, so it is refused (and
    /readyz does not list it); an intact copy serves."""
    src = policy_dir / "default.onnx"
    recorded = (policy_dir / "default.onnx.sha256").read_text().split()[0]
    assert recorded == hashlib.sha256(src.read_bytes()).hexdigest()  # written by export_onnx
    data = bytearray(src.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 4096] = b"\x3f" * 4096  # (the test policy's weights are zeros)
    assert bytes(data) != src.read_bytes()
    for name, content in (("default", bytes(src.read_bytes())), ("bad", bytes(data))):
        (tmp_path / f"{name}.onnx").write_bytes(content)
        (tmp_path / f"{name}.onnx.sha256").write_text(f"{recorded}  {name}.onnx\n")
    with TestClient(create_app(Settings(policies=tmp_path))) as c:
        assert c.get("/readyz").json()["policies"] == ["default"]
        registry = c.app.state.mimicgrasp.registry  # type: ignore[attr-defined]
        assert "does not match the digest recorded at export" in registry.refused["bad"]
        r = c.post("/grasp", json={**GRASP, "policy": "bad"})
        assert r.status_code == 404 and "'bad' is not loaded" in r.json()["detail"]


def test_the_shipped_policies_match_their_recorded_digests() -> None:
    from mimicgrasp.core.policy import OnnxPolicy, recorded_digest

    shipped = sorted((Path(__file__).resolve().parents[1] / "policies").glob("*.onnx"))
    assert shipped
    for path in shipped:
        assert recorded_digest(path) == OnnxPolicy(path).info.sha256, path.name


# -- negotiation, conditional requests, codings, query strictness ------------------------------


@pytest.fixture(scope="module")
def client(policy_dir: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(policies=policy_dir, cache_bytes=8 << 20))) as c:
        yield c


@pytest.mark.parametrize(
    ("accept", "want"),
    [
        ("application/json;q=0.5, model/gltf-binary;q=1", "model/gltf-binary"),
        ("model/gltf-binary;q=0.9, application/json", "application/json"),
        ("model/*, application/json;q=0.1", "model/gltf-binary"),
        ("*/*;q=0.2, model/gltf-binary;q=0", "application/json"),
        ("model/gltf-binary, */*", "model/gltf-binary"),
        ("application/json;q=0", 406),
        ("*/*;q=0", 406),
        ("application/json;q=2", 400),
        ("text/html, image/*", 406),
    ],
)
def test_accept_is_negotiated_by_q_values(client: TestClient, accept: str, want: str | int) -> None:
    r = client.post("/grasp", json={**GRASP, "seed": 31}, headers={"Accept": accept})
    if isinstance(want, int):
        assert r.status_code == want and r.headers["content-type"] == "application/problem+json", r.text
        assert accept in r.json()["detail"] or "q must be" in r.json()["detail"]
    else:
        assert r.status_code == 200 and r.headers["content-type"] == want


def test_if_none_match_compares_weakly_and_takes_lists(client: TestClient) -> None:
    etag = client.post("/grasp", json={**GRASP, "seed": 32}).headers["etag"]
    for inm in (etag, f"W/{etag}", f'"nope", W/{etag}', '"a","b", ' + etag, "*"):
        r = client.post("/grasp", json={**GRASP, "seed": 32}, headers={"If-None-Match": inm})
        assert r.status_code == 304 and r.headers["etag"] == etag, inm
    assert (
        client.post("/grasp", json={**GRASP, "seed": 32}, headers={"If-None-Match": '"nope"'}).status_code
        == 200
    )


@pytest.mark.parametrize(
    ("headers", "named"),
    [
        ({"Content-Type": "application/json", "Content-Encoding": "gzip"}, "gzip"),
        ({"Content-Type": "application/json", "Content-Encoding": "br"}, "br"),
        ({"Content-Type": "application/json; charset=latin-1"}, "latin-1"),
        ({"Content-Type": "text/plain"}, "text/plain"),
    ],
)
def test_codings_and_charsets_not_read_are_415(
    client: TestClient, headers: dict[str, str], named: str
) -> None:
    r = client.post("/grasp", content=orjson.dumps(GRASP), headers=headers)
    assert r.status_code == 415 and named in r.json()["detail"], r.text
    ok = client.post(
        "/grasp", content=orjson.dumps(GRASP), headers={"Content-Type": "application/json; charset=UTF-8"}
    )
    assert ok.status_code == 200


@pytest.mark.parametrize(
    ("query", "named"),
    [
        ("shape=cube&scale=0.5&colour=red", "colour"),
        ("shape=cube&scale=0.5&scale=0.6", "scale"),
        ("shape=cube&scale=0.5&seed=1&seed=2", "seed"),
        ("shape=cube&scale=0.5&format=glb&format=json", "format"),
        ("shape=cube&scale=9", "scale"),
    ],
)
def test_get_is_as_strict_as_post(client: TestClient, query: str, named: str) -> None:
    for _ in range(2):  # the second time too (nothing is cached for a refused request)
        r = client.get(f"/grasp?{query}")
        assert r.status_code == 422 and named in r.json()["detail"], r.text
        assert any(e["field"] == named for e in r.json()["errors"]), r.json()
    post = client.post("/grasp?format=json&format=glb", json=GRASP)
    assert post.status_code == 422 and "format" in post.json()["detail"]


def test_identical_cold_requests_share_one_rollout(policy_dir: Path) -> None:
    """64 identical requests at once with room for 2: one rollout, 64 identical answers, no
    503 (the others wait for the one in flight); a distinct request still gets its own."""
    app = create_app(Settings(policies=policy_dir, max_concurrency=1, max_queue=1, cache_bytes=8 << 20))

    async def run() -> tuple[list[httpx.Response], str]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://t", timeout=60) as c:
                same = [c.post("/grasp", json={**GRASP, "seed": 77}) for _ in range(64)]
                out = await asyncio.gather(*same)
                return list(out), (await c.get("/metrics")).text

    answers, metrics = asyncio.run(run())
    assert {r.status_code for r in answers} == {200}
    assert len({r.content for r in answers}) == 1
    # One request's rollouts (the planner's approaches in turn while none holds), once.
    assert metric_value(metrics, "mimicgrasp_rollouts_total") == len(answers[0].json()["candidates"])
    assert metric_value(metrics, "mimicgrasp_coalesced_total") == 63.0


def test_one_grasp_in_two_formats_shares_its_rollouts(policy_dir: Path) -> None:
    """The viewer's pair (the GLB, and the JSON with the reference) at once: the rollouts run
    once for both, the two answers carry the same grasp; a different seed is its own."""
    app = create_app(Settings(policies=policy_dir, max_concurrency=2, max_queue=4, cache_bytes=8 << 20))
    body = {**GRASP, "seed": 5, "fps": 30}
    glb, js = {"Accept": "model/gltf-binary"}, {"Accept": "application/json"}

    async def run() -> tuple[list[httpx.Response], str]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://t", timeout=60) as c:
                pair = await asyncio.gather(
                    c.post("/grasp", json=body, headers=glb),
                    c.post("/grasp", json={**body, "include_reference": True, "fps": 60}, headers=js),
                    c.post("/grasp", json={**body, "skeleton": "mixamo", "root": "wrist"}, headers=glb),
                )
                other = await c.post("/grasp", json={**body, "seed": 6}, headers=js)
                return [*pair, other], (await c.get("/metrics")).text

    (g, j, g2, other), metrics = asyncio.run(run())
    assert [r.status_code for r in (g, j, g2, other)] == [200] * 4
    assert g.content[:4] == b"glTF" and g2.content[:4] == b"glTF" and g.content != g2.content
    answer = j.json()
    assert "reference" in answer and answer["fps"] == 60
    extras = orjson.loads(g.content[20 : 20 + int.from_bytes(g.content[12:16], "little")])["extras"]
    assert extras["metrics"] == answer["metrics"]  # the same grasp, serialised twice
    # The pair's rollouts once (the physics check's approaches in turn), and the other seed's.
    rollouts = metric_value(metrics, "mimicgrasp_rollouts_total")
    assert rollouts == len(answer["candidates"]) + len(other.json()["candidates"]), metrics
    assert metric_value(metrics, "mimicgrasp_coalesced_total") == 2.0


def test_the_sdk_raises_a_diverged_rollout_at_once(nan_policy_dir: Path) -> None:
    """End to end: the real app's 500 for a policy answering NaN carries x-should-retry:
    false, and the SDK raises it after one request, sleeping never (a retry diverges alike)."""
    from mimicgrasp.client import GraspClient, ServerError

    app = create_app(Settings(policies=nan_policy_dir))
    paths: list[str] = []

    async def counting(scope: dict[str, object], receive: object, send: object) -> None:
        if scope["type"] == "http":
            paths.append(str(scope["path"]))
        await app(scope, receive, send)  # type: ignore[arg-type]

    with TestClient(counting) as tc, GraspClient("http://testserver", transport=tc._transport) as sdk:
        started = time.monotonic()
        with pytest.raises(ServerError) as err:
            sdk.grasp("sphere", 0.7, policy="nan")
        assert err.value.status == 500 and "non-finite" in str(err.value.problem["detail"])
        assert paths == ["/grasp"] and time.monotonic() - started < 5.0
        served = sdk.grasp("sphere", 0.7)  # the same client: the other policy serves
        assert paths == ["/grasp", "/grasp"] and len(served.frames.dof) == len(served.frames.time) > 100
