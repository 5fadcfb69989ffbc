"""The SDK against the real app in process and over loopback, with failures on purpose."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from mimicgrasp.client import (
    AsyncGraspClient,
    BadRequest,
    ConnectionFailed,
    GraspClient,
    LocalValidationError,
    NotFound,
    Overloaded,
)
from mimicgrasp.client import _constants as C
from mimicgrasp.client.cli import main as cli
from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings

from .test_server import policy_dir  # noqa: F401
from .test_server_uvicorn import running_server


@pytest.fixture(scope="module")
def app_client(policy_dir: Path) -> Iterator[TestClient]:  # noqa: F811
    with TestClient(create_app(Settings(policies=policy_dir))) as tc:
        yield tc


@pytest.fixture
def sdk(app_client: TestClient) -> Iterator[GraspClient]:
    with GraspClient("http://testserver", transport=app_client._transport) as c:
        yield c


def test_grasp_json_glb_and_numpy(sdk: GraspClient, tmp_path: Path) -> None:
    res = sdk.grasp("sphere", 0.75, finger_scale=[1.0, 1.0, 1.1, 1.0, 0.9], seed=2, fps=20)
    assert 0.0 <= res.metrics.sim <= 1.0
    arrays = res.to_numpy()
    assert arrays["dof"].shape == (len(arrays["time"]), 20)
    assert arrays["joint_quat"].shape[1:] == (15, 4)
    assert res.request_id
    glb = sdk.grasp_glb("cube", 0.6)
    assert glb[:4] == b"glTF"
    path = sdk.save_glb(tmp_path / "g.glb", "cube", 0.6)
    assert path.read_bytes() == glb


def test_sync_and_async_give_identical_results(policy_dir: Path, sdk: GraspClient) -> None:  # noqa: F811
    async def run() -> bytes:
        app = create_app(Settings(policies=policy_dir))
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with AsyncGraspClient("http://testserver", transport=transport) as c:
                r = await c.grasp("cylinder", 0.9, seed=5)
                many = await c.grasp_many([c.build_request("sphere", 0.5), c.build_request("cube", 0.5)])
                assert all(not isinstance(m, Exception) for m in many)
                return r.response.model_dump_json().encode()

    assert asyncio.run(run()) == sdk.grasp("cylinder", 0.9, seed=5).response.model_dump_json().encode()


def test_cheap_mistakes_fail_before_io_with_the_servers_message(app_client: TestClient) -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return httpx.Response(500)

    with GraspClient("http://x", transport=httpx.MockTransport(handler)) as c:
        for shape, scale in (("sphere", -1.0), ("torus", 0.5)):
            with pytest.raises(LocalValidationError) as err:
                c.grasp(shape, scale)
            server = app_client.post(
                "/grasp",
                json={
                    "object": {"shape": shape, "scale": scale},
                    "hand": {"finger_scale": 1.0},
                    "policy": "default",
                    "seed": 0,
                    "fps": 30,
                    "skeleton": "native",
                    "include_reference": False,
                },
            )
            assert err.value.problem["detail"] == server.json()["detail"]
    assert calls == []


def _flaky(statuses: list[int], retry_after: str | None = None) -> tuple[httpx.MockTransport, list[int]]:
    seen: list[int] = []

    def handler(request: httpx.Request) -> httpx.Response:
        status = statuses[len(seen)] if len(seen) < len(statuses) else 200
        seen.append(status)
        if status == 200:
            return httpx.Response(200, json={"status": "ready", "policies": ["default"]})
        headers = {"Retry-After": retry_after} if retry_after else {}
        return httpx.Response(
            status, json={"title": "x", "status": status, "detail": f"status {status}"}, headers=headers
        )

    return httpx.MockTransport(handler), seen


def test_retries_honour_retry_after_and_never_retry_other_4xx(monkeypatch: pytest.MonkeyPatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr("mimicgrasp.client._sync.time.sleep", slept.append)
    transport, seen = _flaky([503, 429, 502], retry_after="2")
    with GraspClient("http://x", transport=transport) as c:
        assert c.health()["status"] == "ready"
    assert seen == [503, 429, 502, 200] and slept == [2.0, 2.0, 2.0]
    transport, seen = _flaky([503], retry_after="3600")
    with GraspClient("http://x", transport=transport) as c:
        c.health()
    assert slept[-1] == C.RETRY_AFTER_CAP_S
    for status in (400, 401, 404, 413, 422):
        transport, seen = _flaky([status])
        with GraspClient("http://x", transport=transport) as c, pytest.raises(Exception) as err:
            c.policies()
        assert seen == [status] and err.value.status == status  # type: ignore[attr-defined]


def test_backoff_grows_with_jitter_and_gives_up(monkeypatch: pytest.MonkeyPatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr("mimicgrasp.client._sync.time.sleep", slept.append)

    def down(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=request)

    with GraspClient("http://x", transport=httpx.MockTransport(down)) as c, pytest.raises(ConnectionFailed):
        c.policies()
    assert len(slept) == C.MAX_RETRIES
    for k, s in enumerate(slept):
        base = C.BACKOFF_BASE_S * 2**k
        assert base / 2 <= s <= base
    transport, seen = _flaky([503] * 10)
    with GraspClient("http://x", transport=transport) as c, pytest.raises(Overloaded) as err:
        c.policies()
    assert len(seen) == C.MAX_RETRIES + 1 and err.value.status == 503


def test_grasp_many_keeps_order_and_per_item_errors(sdk: GraspClient) -> None:
    reqs = [
        sdk.build_request("sphere", 0.5),
        sdk.build_request("cube", 0.7, policy="nosuch"),
        sdk.build_request("cylinder", 0.6),
    ]
    out = sdk.grasp_many(reqs, concurrency=2)
    assert isinstance(out[1], NotFound) and "nosuch" in str(out[1])
    assert [r.response.request.object.shape for r in (out[0], out[2])] == ["sphere", "cylinder"]  # type: ignore[union-attr]


def test_environment_supplies_url_and_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MIMICGRASP_URL", "http://example.invalid:9")
    monkeypatch.setenv("MIMICGRASP_API_KEY", "k")
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json={"policies": []})

    with GraspClient(transport=httpx.MockTransport(handler)) as c:
        c.policies()
    assert str(seen[0].url).startswith("http://example.invalid:9/") and seen[0].headers["x-api-key"] == "k"


def test_cli_end_to_end(policy_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: F811
    with running_server(policy_dir) as base:
        assert cli(["--url", base, "grasp", "sphere", "--scale", "0.75", "-o", str(tmp_path / "g.glb")]) == 0
        assert (tmp_path / "g.glb").read_bytes()[:4] == b"glTF"
        assert cli(["--url", base, "grasp", "cube", "--scale", "0.5", "-o", str(tmp_path / "g.json")]) == 0
        assert json.loads((tmp_path / "g.json").read_text())["dof_names"][0] == "thumb_cmc_abd"
        csv_path = tmp_path / "objects.csv"
        csv_path.write_text("shape,scale,policy,name\nsphere,0.6,default,a\ncube,0.7,nosuch,b\n")
        assert cli(["--url", base, "batch", str(csv_path), "-o", str(tmp_path / "out")]) == 1
        out = capsys.readouterr().out
        assert "1 succeeded, 1 failed" in out and "404: policy 'nosuch'" in out
        assert (tmp_path / "out" / "a.json").exists()
        assert cli(["--url", base, "policies"]) == 0 and "default" in capsys.readouterr().out
        assert cli(["--url", base, "health"]) == 0 and '"ready"' in capsys.readouterr().out
        assert cli(["--url", base, "grasp", "torus", "--scale", "0.5", "-o", str(tmp_path / "x.glb")]) == 1
        err = capsys.readouterr().err
        assert err.startswith("error: 422: object.shape") and "Traceback" not in err


def test_bad_request_class(sdk: GraspClient) -> None:
    assert issubclass(LocalValidationError, BadRequest)
    assert np.isfinite(sdk.grasp("sphere", 0.3).metrics.eta)
