"""The SDK against the real app in process and over loopback, with failures on purpose."""

from __future__ import annotations

import asyncio
import collections
import hashlib
import inspect
import json
import math
import os
import re
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from mimicgrasp import wire
from mimicgrasp.client import (
    APIError,
    AsyncGraspClient,
    BadRequest,
    ConnectionFailed,
    GraspClient,
    LocalValidationError,
    NotFound,
    Object,
    Overloaded,
    ServerError,
)
from mimicgrasp.client import _constants as C
from mimicgrasp.client.cli import main as cli
from mimicgrasp.core.approach import ATTEMPTS_DEFAULT, candidates
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import best_candidate, rollout, until_held
from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings

from .test_server_uvicorn import running_server

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def app_client(policy_dir: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(policies=policy_dir))) as tc:
        yield tc


@pytest.fixture
def sdk(app_client: TestClient) -> Iterator[GraspClient]:
    with GraspClient("http://testserver", transport=app_client._transport) as c:
        yield c


def test_grasp_json_glb_and_numpy(sdk: GraspClient, policy_dir: Path, tmp_path: Path) -> None:
    res = sdk.grasp("sphere", 0.75, finger_scale=[1.0, 1.0, 1.1, 1.0, 0.9], seed=2, fps=20)
    # The typed result is the core's answer to the same request, as the wire rounds it: the
    # physics check's approaches in turn while none holds.
    policy, ball = OnnxPolicy(policy_dir / "default.onnx"), ObjectSpec("sphere", 0.75)
    hand = HandSpec.from_scale([1.0, 1.0, 1.1, 1.0, 0.9])
    tried = until_held(
        lambda a: rollout(policy, ball, hand, seed=2, approach=a), candidates(ball, hand)[:ATTEMPTS_DEFAULT]
    )
    core = tried[best_candidate(tried)].metrics
    assert len(res.response.candidates) == len(tried)
    assert res.metrics.sim == pytest.approx(core.sim, abs=1e-6)
    assert res.metrics.hold_success == core.hold_success
    assert res.metrics.max_penetration_mm == pytest.approx(core.max_penetration_mm, abs=1e-3)
    arrays = res.to_numpy()
    assert arrays["dof"].shape == (len(arrays["time"]), 20)
    assert arrays["joint_quat"].shape[1:] == (15, 4)
    assert res.request_id
    glb = sdk.grasp_glb("cube", 0.6)
    assert glb[:4] == b"glTF"
    path = sdk.save_glb(tmp_path / "g.glb", "cube", 0.6)
    assert path.read_bytes() == glb


def test_sync_and_async_give_identical_results(policy_dir: Path, sdk: GraspClient) -> None:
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
    app, seen = _scripted([500])
    with GraspClient("http://testserver", transport=_transport(app)) as c:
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
            assert isinstance(err.value, BadRequest) and err.value.status == server.status_code == 422
    assert seen == []


class _Seen(list[int]):
    """The statuses a scripted app answered, and each request's headers."""

    headers: list[dict[str, str]]


def _scripted(statuses: list[int], headers: dict[str, str] | None = None) -> tuple[Any, _Seen]:
    """A real ASGI app that answers its requests with ``statuses`` in turn (then 200), each
    error a problem body with ``headers`` (e.g. Retry-After); ``seen`` records them."""
    seen = _Seen()
    seen.headers = []

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":  # nothing to start or stop
            while (await receive())["type"] != "lifespan.shutdown":
                await send({"type": "lifespan.startup.complete"})
            await send({"type": "lifespan.shutdown.complete"})
            return
        status = statuses[len(seen)] if len(seen) < len(statuses) else 200
        seen.append(status)
        seen.headers.append({k.decode(): v.decode() for k, v in scope["headers"]})
        body: dict[str, Any]
        if status == 200:
            body, extra = {"status": "ready", "policies": []}, {}
        else:
            body = {"title": "Scripted", "status": status, "detail": f"status {status} on {scope['path']}"}
            extra = headers or {}
        raw = [(b"content-type", b"application/json")] + [(k.encode(), v.encode()) for k, v in extra.items()]
        await send({"type": "http.response.start", "status": status, "headers": raw})
        await send({"type": "http.response.body", "body": json.dumps(body).encode()})

    return app, seen


def _transport(app: Any) -> httpx.BaseTransport:
    """Starlette's transport: a sync httpx client runs the ASGI app in process."""
    return TestClient(app)._transport


def test_retries_honour_retry_after_and_never_retry_other_4xx(monkeypatch: pytest.MonkeyPatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr("mimicgrasp.client._sync.time.sleep", slept.append)
    app, seen = _scripted([503, 429, 502], {"Retry-After": "2"})
    with GraspClient("http://testserver", transport=_transport(app)) as c:
        assert c.health()["status"] == "ready"
    assert seen == [503, 429, 502, 200] and slept == [2.0, 2.0, 2.0]
    app, seen = _scripted([503], {"Retry-After": "3600"})
    with GraspClient("http://testserver", transport=_transport(app)) as c:
        c.health()
    assert slept[-1] == C.RETRY_AFTER_CAP_S
    for status in (400, 401, 404, 413, 422):
        app, seen = _scripted([status])
        with GraspClient("http://testserver", transport=_transport(app)) as c, pytest.raises(APIError) as err:
            c.policies()
        assert seen == [status] and err.value.status == status


def test_backoff_grows_with_jitter_and_gives_up(monkeypatch: pytest.MonkeyPatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr("mimicgrasp.client._sync.time.sleep", slept.append)
    with socket.socket() as sock:  # a loopback port that nothing listens on: refused
        sock.bind(("127.0.0.1", 0))
        closed = sock.getsockname()[1]
    with GraspClient(f"http://127.0.0.1:{closed}") as c, pytest.raises(ConnectionFailed):
        c.policies()
    assert len(slept) == C.MAX_RETRIES
    for k, s in enumerate(slept):
        base = C.BACKOFF_BASE_S * 2**k
        assert base / 2 <= s <= base
    app, seen = _scripted([503] * 10)
    with GraspClient("http://testserver", transport=_transport(app)) as c, pytest.raises(Overloaded) as err:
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
    app, seen = _scripted([])
    with GraspClient(transport=_transport(app)) as c:
        assert c.base_url == "http://example.invalid:9"
        c.policies()
    assert seen.headers[0]["host"] == "example.invalid:9" and seen.headers[0]["x-api-key"] == "k"


def test_cli_end_to_end(policy_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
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


def test_the_sdk_sends_every_request_field(sdk: GraspClient) -> None:
    """Every field of the wire's request is a keyword of build_request (a field added to the
    contract and not to the SDK fails here), and each reaches the server as sent."""
    params = set(inspect.signature(GraspClient.build_request).parameters)
    fields = set(wire.ObjectRequest.model_fields) | set(wire.HandRequest.model_fields)
    fields |= set(wire.GraspRequest.model_fields) - {"object", "hand"}
    assert fields <= params, fields - params
    sent = dict(position=(0.02, -0.01), yaw=0.4, finger_scale=[1.0, 1.1, 1.0, 0.9, 1.0], seed=3, fps=25)
    res = sdk.grasp("cube", 0.7, **sent, skeleton="mixamo", include_reference=True)
    echoed = res.response.request
    assert echoed.object.position == (0.02, -0.01) and echoed.object.yaw == 0.4
    assert echoed.hand.finger_scale == [1.0, 1.1, 1.0, 0.9, 1.0]
    assert (echoed.seed, echoed.fps, echoed.skeleton) == (3, 25, "mixamo")
    assert res.response.reference is not None
    # The object stands where it was asked to: its first frame is at the requested (x, y).
    assert res.frames.object_pos[0][:2] == pytest.approx([0.02, -0.01], abs=1e-3)


def test_a_500_the_server_says_not_to_retry_is_raised_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    slept: list[float] = []
    monkeypatch.setattr("mimicgrasp.client._sync.time.sleep", slept.append)
    # The server's answer to a diverged rollout (server/: "Simulation diverged", 500).
    app, seen = _scripted([500] * 10, {"x-should-retry": "false"})
    with GraspClient("http://testserver", transport=_transport(app)) as c, pytest.raises(ServerError) as err:
        c.grasp("sphere", 0.75)
    assert seen == [500] and slept == [] and err.value.status == 500
    assert "/grasp" in str(err.value.problem["detail"])
    # Without the header a 500 is retried; with "true" even a 400 is.
    for status, headers in ((500, {}), (400, {"x-should-retry": "true"})):
        app, seen = _scripted([status] * 10, headers)
        with (
            GraspClient("http://testserver", transport=_transport(app)) as c,
            pytest.raises(ServerError if status == 500 else BadRequest),
        ):
            c.grasp("sphere", 0.75)
        assert len(seen) == C.MAX_RETRIES + 1


def test_the_async_client_honours_the_same_header() -> None:
    async def run() -> list[int]:
        app, seen = _scripted([500] * 10, {"x-should-retry": "false"})
        async with AsyncGraspClient("http://testserver", transport=httpx.ASGITransport(app=app)) as c:
            with pytest.raises(ServerError):
                await c.grasp("sphere", 0.75)
        return list(seen)

    assert asyncio.run(run()) == [500]


def test_batch_writes_glb_and_names_the_row_and_column_of_a_mistake(
    policy_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.csv"
    good.write_text(
        'shape,scale,finger_scale,x,yaw,name\nsphere,0.6,,,,ball\ncube,0.7,"[1,1,1,1,0.9]",0.01,0.3,\n'
    )
    with running_server(policy_dir) as base:
        assert cli(["--url", base, "batch", str(good), "-o", str(tmp_path / "out"), "--format", "glb"]) == 0
    written = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert written == ["0002_cube_0.7.glb", "ball.glb"]
    assert all((tmp_path / "out" / n).read_bytes()[:4] == b"glTF" for n in written)
    assert "2 succeeded, 0 failed" in capsys.readouterr().out
    # The README's example CSV, as printed.
    example = tmp_path / "objects.csv"
    example.write_text(_readme_block("CLI", ""))
    with running_server(policy_dir) as base:
        assert cli(["--url", base, "batch", str(example), "-o", str(tmp_path / "readme")]) == 0
    assert sorted(p.name for p in (tmp_path / "readme").iterdir()) == ["ball.json", "long-fingers.json"]
    assert "2 succeeded, 0 failed" in capsys.readouterr().out
    cases = {
        "shape,scale\nsphere,0.6\ncube,9\n": "bad.csv row 3, column scale: Input should be less",
        "shape,scale\nsphere,big\n": "bad.csv row 2, column scale: expected a number, got 'big'",
        "shape,scale,x\nsphere,0.6,0.5\n": "bad.csv row 2, column x: ",
        "shape,scale,seed\ntorus,0.6,1\n": "bad.csv row 2, column shape: ",
        "shape,scale,colour\nsphere,0.6,red\n": "bad.csv row 1, column colour: unknown column",
        "scale,seed\n0.6,1\n": "bad.csv row 1, column shape: the header row has no 'shape' column",
        "shape,size\nbox,0.05 0.05\n": "bad.csv row 2, column size: Field required",
        "shape,size\nbox,0.05 wide 0.1\n": "bad.csv row 2, column size: expected numbers separated by spaces",
        "shape,radius\ncapsule,0.02\n": "bad.csv row 2, column object: Value error, shape 'capsule' needs",
        "shape,radius,orientation\nsphere,0.03,0 0 0 2\n": "bad.csv row 2, column orientation: ",
    }
    bad = tmp_path / "bad.csv"
    for text, message in cases.items():
        bad.write_text(text)
        assert cli(["--url", "http://127.0.0.1:9", "batch", str(bad), "-o", str(tmp_path / "x")]) == 2
        assert capsys.readouterr().err.startswith(f"error: {message}"), text


def test_the_sdk_and_cli_take_every_object_form(
    sdk: GraspClient, policy_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    box = sdk.grasp("box", size=(0.05, 0.05, 0.12), fps=10)
    assert (
        box.response.request.object.size == (0.05, 0.05, 0.12) and box.response.request.object.scale is None
    )
    assert box.frames.object_pos[0][2] == pytest.approx(0.06, abs=1e-6)
    lying = Object(shape="cylinder", radius=0.02, height=0.18, orientation=(0.7071068, 0.0, 0.0, 0.7071068))
    res = sdk.grasp(lying, fps=10)
    assert res.response.request.object.orientation == pytest.approx(
        (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
    )
    assert res.frames.object_pos[0][2] == pytest.approx(0.02, abs=1e-6)
    assert res.metrics.eta_m_per_lambda is None
    with pytest.raises(TypeError, match="radius"):
        sdk.grasp(lying, radius=0.03)
    with pytest.raises(LocalValidationError, match="height is missing"):
        sdk.grasp("cylinder", radius=0.03)
    csv_path = tmp_path / "forms.csv"
    csv_path.write_text(
        "shape,scale,size,radius,height,orientation\n"
        "box,,0.12 0.07 0.04,,,\n"
        'capsule,,,0.02,0.11,"0.7071068 0 0 0.7071068"\n'
        "cube,0.6,,,,\n"
    )
    with running_server(policy_dir) as base:
        out = tmp_path / "box.glb"
        argv = [
            "--url",
            base,
            "grasp",
            "box",
            "--size",
            "0.05",
            "0.05",
            "0.12",
            "--orientation",
            "0",
            "0",
            "0",
            "1",
        ]
        assert cli([*argv, "-o", str(out)]) == 0
        assert out.read_bytes()[:4] == b"glTF"
        assert cli(["--url", base, "batch", str(csv_path), "-o", str(tmp_path / "forms")]) == 0
    written = sorted(p.name for p in (tmp_path / "forms").iterdir())
    assert written == ["0001_box_0.12x0.07x0.04.json", "0002_capsule_r0.02_h0.11.json", "0003_cube_0.6.json"]
    capsule = json.loads((tmp_path / "forms" / written[1]).read_text())
    assert capsule["frames"]["object_pos"][0][2] == pytest.approx(0.02, abs=1e-6)
    assert "3 succeeded, 0 failed" in capsys.readouterr().out


def _readme_block(heading: str, language: str) -> str:
    """The first code block in ``language`` ("" for none) of the README's section ``heading``."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return next(body for lang, body in re.findall(r"```(\w*)\n(.*?)```", section, re.S) if lang == language)


def test_the_readmes_sdk_example_runs_in_a_client_only_venv(policy_dir: Path, tmp_path: Path) -> None:
    """`pip install ./client` into a fresh venv (httpx and pydantic: no numpy, no MuJoCo),
    then the README's SDK example, as printed, against a real server on loopback."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", str(ROOT / "client")],
        check=True,
        capture_output=True,
        timeout=600,
    )
    absent = "import importlib.util as u; print([m for m in ('numpy', 'mujoco', 'torch') if u.find_spec(m)])"
    assert subprocess.run([str(py), "-c", absent], capture_output=True, text=True).stdout.strip() == "[]"
    script = tmp_path / "example.py"
    script.write_text(_readme_block("SDK", "python"))
    with running_server(policy_dir) as base:
        out = subprocess.run(
            [str(py), str(script)],
            cwd=tmp_path,
            env={"MIMICGRASP_URL": base, "PATH": "/usr/bin:/bin"},
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("Sim ") and "frames of 20 joint angles" in out.stdout
    assert (tmp_path / "grasp.glb").read_bytes()[:4] == b"glTF"


# --- meshes: POST /objects, grasps by id or by file, the re-upload to a replica that lacks it

HELDOUT = ROOT / "tests" / "data" / "meshes"
ID = "0123456789abcdef0123456789abcdef"  # a well-formed mesh id (32 hex digits) no server holds


def _has_objects_route(policy_dir: Path) -> bool:
    """The app's own OpenAPI document lists POST /objects."""
    paths = create_app(Settings(policies=policy_dir)).openapi()["paths"]
    return "post" in paths.get("/objects", {})


@pytest.fixture
def objects_route(policy_dir: Path) -> None:
    """The server's POST /objects (issue 18 section 2) lands on another branch: these tests
    skip where the app has no such route, and only there."""
    if not _has_objects_route(policy_dir):
        pytest.skip("this server has no POST /objects route (issue 18 section 2) yet")


def _replica_env(folder: Path) -> dict[str, str]:
    """Settings for a replica of its own: every path setting about objects or meshes (the
    mesh store) points into ``folder``, and so do the user's home and cache folders."""
    env = {"HOME": str(folder), "XDG_CACHE_HOME": str(folder / "cache")}
    for name, f in Settings.model_fields.items():
        if ("object" in name or "mesh" in name) and "Path" in str(f.annotation):
            env[f"MIMICGRASP_{name.upper()}"] = str(folder / name)
    return env


class _Switch(httpx.BaseTransport):
    """A load balancer that moved the client to another replica: each request goes over real
    loopback HTTP to ``target`` (a base URL), whatever host the client names."""

    def __init__(self, target: str) -> None:
        self.target = target
        self._http = httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        target = httpx.URL(self.target)
        request.url = request.url.copy_with(host=target.host, port=target.port)
        return self._http.handle_request(request)


def test_a_mesh_the_sdk_cannot_send_fails_before_any_request(tmp_path: Path) -> None:
    from mimicgrasp.client import MeshFileError

    app, seen = _scripted([])
    (tmp_path / "mug.ply").write_bytes(b"ply\n")
    (tmp_path / "mug.obj").write_text("v 0 0 0\n")
    with GraspClient("http://testserver", transport=_transport(app)) as c:
        cases = {
            lambda: c.upload(
                tmp_path / "mug.ply"
            ): "expected a mesh file ending .glb, .obj, .stl, got 'mug.ply'",
            lambda: c.grasp(str(tmp_path / "mug.ply")): "got 'mug.ply'",
            lambda: c.upload(tmp_path / "none.stl"): "no such mesh file",
            lambda: c.upload(b"solid x", size=0.1): "bytes need content_type=",
            lambda: c.upload(b"solid x", content_type="model/ply"): "content_type: expected one of",
            lambda: c.upload(tmp_path / "mug.obj", size=-0.1): "size: expected the longest extent",
            lambda: c.upload(tmp_path / "mug.obj", size=float("nan")): "got nan",
            lambda: c.upload(tmp_path / "mug.obj", up="x"): "up: expected one of ['y', 'z'], got 'x'",
            lambda: c.grasp(tmp_path / "mug.obj", up="-z"): "got '-z'",
        }
        for call, message in cases.items():
            with pytest.raises(MeshFileError, match=re.escape(message)):
                call()
        with pytest.raises(LocalValidationError, match="exactly one of shape"):
            c.grasp("sphere", 0.5, mesh="0123456789abcdef0123456789abcdef")
        with pytest.raises(LocalValidationError, match=r"object\.mesh"):
            c.grasp(mesh="not-hex")
    assert seen == []


def _scripted_replicas() -> tuple[Any, dict[str, list[tuple[str, str, int]]], dict[str, Any]]:
    """Two replicas that share nothing, as scripted ASGI apps behind one switch: each holds
    the meshes uploaded to it (but a replica in ``state["forgetful"]``); a grasp naming another
    answers 404 unknown-object. ``log``: per replica, (method, path, status); ``state["to"]``:
    where requests go."""
    held: dict[str, set[str]] = collections.defaultdict(set)
    log: dict[str, list[tuple[str, str, int]]] = collections.defaultdict(list)
    state: dict[str, Any] = {"to": "a", "bodies": [], "forgetful": set()}

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            while (await receive())["type"] != "lifespan.shutdown":
                await send({"type": "lifespan.startup.complete"})
            await send({"type": "lifespan.shutdown.complete"})
            return
        body = b""
        while True:
            message = await receive()
            body += message.get("body", b"")
            if not message.get("more_body"):
                break
        replica, path = state["to"], scope["path"]
        if path == "/objects":
            mesh = hashlib.sha256(body + scope["query_string"]).hexdigest()[:32]
            state["bodies"].append((body, scope["query_string"].decode(), dict(scope["headers"])))
            status = 200 if mesh in held[replica] else 201
            if replica not in state["forgetful"]:
                held[replica].add(mesh)
            info = {"id": mesh, "extents": [0.1, 0.08, 0.06], "vertices": 8, "faces": 12, "hulls": 1}
            more = {"convex": True, "volume": 4.8e-4, "format": "stl", "up": "z", "size": 0.1}
            out = json.dumps({**info, **more, "watertight": True}).encode()
        else:
            mesh = json.loads(body)["object"]["mesh"]
            status = 200 if mesh in held[replica] else 404
            problem = {"type": "urn:mimicgrasp:problem:unknown-object", "status": 404, "title": "x"}
            out = b"glTF" if status == 200 else json.dumps({**problem, "detail": f"no mesh {mesh}"}).encode()
        log[replica].append((scope["method"], path, status))
        await send({"type": "http.response.start", "status": status, "headers": []})
        await send({"type": "http.response.body", "body": out})

    return app, log, state


def test_the_sdk_re_uploads_once_to_a_replica_that_lacks_the_mesh(tmp_path: Path) -> None:
    """The SDK's own bookkeeping (id -> what it sent), on scripted replicas; the same against
    the real server: test_a_mesh_round_trips_between_real_replicas."""
    mesh = tmp_path / "duck.stl"
    mesh.write_bytes(b"solid duck\nendsolid duck\n")
    app, log, state = _scripted_replicas()
    with GraspClient("http://testserver", transport=_transport(app)) as c:
        info = c.upload(mesh, size=0.08, up="z")
        assert (list(info.extents), info.hulls) == ([0.1, 0.08, 0.06], 1)
        assert c.grasp_glb(mesh, size=0.08, up="z") == b"glTF"  # the same file: not sent again
        assert log["a"] == [("POST", "/objects", 201), ("POST", "/grasp", 200)]
        state["to"] = "b"  # a replica that never saw it
        assert c.grasp_glb(mesh=info.id) == b"glTF"
        assert log["b"] == [("POST", "/grasp", 404), ("POST", "/objects", 201), ("POST", "/grasp", 200)]
        first, again = state["bodies"]
        assert again[0] == first[0] == mesh.read_bytes() and again[1] == first[1] == "size=0.08&up=z"
        assert again[2][b"content-type"] == b"model/stl"
        state["to"] = "c"  # a replica that loses it at once: one re-upload, then the 404 stands
        state["forgetful"].add("c")
        with pytest.raises(NotFound):
            c.grasp_glb(mesh=info.id)
        assert log["c"] == [("POST", "/grasp", 404), ("POST", "/objects", 201), ("POST", "/grasp", 404)]


def test_a_404_is_not_retried_for_a_mesh_this_client_never_sent() -> None:
    app, log, _ = _scripted_replicas()
    with GraspClient("http://testserver", transport=_transport(app)) as c, pytest.raises(NotFound) as err:
        c.grasp_glb(mesh=ID)
    assert log["a"] == [("POST", "/grasp", 404)] and err.value.problem["type"].endswith("unknown-object")


def test_the_async_client_re_uploads_the_same_way(tmp_path: Path) -> None:
    mesh = tmp_path / "mug.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    app, log, state = _scripted_replicas()

    async def run() -> bytes:
        async with AsyncGraspClient("http://testserver", transport=httpx.ASGITransport(app=app)) as c:
            await c.grasp_glb(mesh, size=0.1)
            state["to"] = "b"
            return await c.grasp_glb(str(mesh), size=0.1)  # known id: no upload, then the 404

    assert asyncio.run(run()) == b"glTF"
    assert log["a"] == [("POST", "/objects", 201), ("POST", "/grasp", 200)]
    assert log["b"] == [("POST", "/grasp", 404), ("POST", "/objects", 201), ("POST", "/grasp", 200)]
    assert state["bodies"][1][1] == "size=0.1" and state["bodies"][1][2][b"content-type"] == b"model/obj"


def test_batch_names_the_row_and_column_of_a_mesh_mistake(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "mug.obj").write_text("v 0 0 0\n")
    cases = {
        "mesh,size\nmug.ply,0.1\n": "bad.csv row 2, column mesh: expected a mesh file ending .glb, .obj",
        "mesh,size\nnone.stl,0.1\n": "bad.csv row 2, column mesh: no such mesh file",
        "mesh,size\nmug.obj,0.1 0.1 0.1\n": "bad.csv row 2, column size: a mesh file takes one size",
        "mesh,up\nmug.obj,x\n": "bad.csv row 2, column up: up: expected one of ['y', 'z'], got 'x'",
        f"mesh,up\n{ID},z\n": "bad.csv row 2, column up: up belongs to a mesh file",
        f"shape,mesh,scale\nsphere,{ID},0.5\n": "bad.csv row 2, column object: Value error, ",
        "mesh,seed\nnot-an-id,1\n": "bad.csv row 2, column mesh: expected a mesh file ending",
    }
    bad = tmp_path / "bad.csv"
    for text, message in cases.items():
        bad.write_text(text)
        assert cli(["--url", "http://127.0.0.1:9", "batch", str(bad), "-o", str(tmp_path / "x")]) == 2
        assert capsys.readouterr().err.startswith(f"error: {message}"), text


def _heldout(fmt: str) -> tuple[Path, dict[str, Any]]:
    """The first held-out mesh of a format (tests/data/meshes/heldout.json), and its entry."""
    manifest = json.loads((HELDOUT / "heldout.json").read_text())
    entry = next(m for m in manifest["meshes"] if m["format"] == fmt)
    return HELDOUT / entry["file"], entry


@pytest.mark.usefixtures("objects_route")
def test_a_mesh_round_trips_between_real_replicas(policy_dir: Path, tmp_path: Path) -> None:
    """Two real replicas on loopback, sharing nothing: the mesh uploaded to the first is unknown
    to the second (404 unknown-object); the SDK sends it there and the grasp goes through."""
    path, entry = _heldout("stl")
    with (
        running_server(policy_dir, env=_replica_env(tmp_path / "a")) as a,
        running_server(policy_dir, env=_replica_env(tmp_path / "b")) as b,
    ):
        switch = _Switch(a)
        with GraspClient("http://replica", transport=switch) as c:
            info = c.upload(path, size=entry["size_m"], up=entry["up"])
            assert max(info.extents) == pytest.approx(entry["size_m"], rel=1e-3)
            assert (
                c.upload(path.read_bytes(), size=entry["size_m"], up=entry["up"], content_type="model/stl")
                == info
            )
            assert c.get_object(info.id) == info
            lost = httpx.post(f"{b}/grasp", json={"object": {"mesh": info.id}}, timeout=60)
            assert lost.status_code == 404 and re.split("[/:]", lost.json()["type"])[-1] == "unknown-object"
            switch.target = b
            res = c.grasp(mesh=info.id, fps=10)
            assert res.response.request.object.mesh == info.id
            assert res.frames.object_pos[0][2] == pytest.approx(info.extents[2] / 2, abs=2e-3)
            assert c.get_object(info.id) == info  # now the second replica holds it too
            glb = c.grasp_glb(path, size=entry["size_m"], up=entry["up"], fps=10)
            assert glb[:4] == b"glTF"
        got = httpx.get(f"{b}/grasp", params={"mesh": info.id, "fps": 10}, timeout=60)
        assert got.status_code == 200 and got.json()["request"]["object"]["mesh"] == info.id


@pytest.mark.usefixtures("objects_route")
def test_the_cli_uploads_grasps_and_batches_meshes(
    policy_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stl, stl_entry = _heldout("stl")
    obj, obj_entry = _heldout("obj")
    with running_server(policy_dir, env=_replica_env(tmp_path / "srv")) as base:
        assert cli(["--url", base, "upload", str(stl), "--size", str(stl_entry["size_m"]), "--up", "z"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert set(info) >= {"id", "extents", "vertices", "faces", "hulls", "watertight"}
        assert max(info["extents"]) == pytest.approx(stl_entry["size_m"], rel=1e-3)
        out = tmp_path / "mesh.glb"
        size = str(obj_entry["size_m"])
        assert (
            cli(["--url", base, "grasp", str(obj), "--size", size, "--up", obj_entry["up"], "-o", str(out)])
            == 0
        )
        assert out.read_bytes()[:4] == b"glTF" and "sim " in capsys.readouterr().out
        assert (
            cli(["--url", base, "grasp", info["id"], "--fps", "10", "-o", str(tmp_path / "by-id.json")]) == 0
        )
        assert json.loads((tmp_path / "by-id.json").read_text())["request"]["object"]["mesh"] == info["id"]
        csv_path = tmp_path / "meshes.csv"
        (tmp_path / "m").mkdir()
        (tmp_path / "m" / obj.name).write_bytes(obj.read_bytes())
        up = obj_entry["up"]
        rows = [f"m/{obj.name},{size},{up},10,rel", f"{info['id']},,,10,", f"{obj},{size},{up},10,abs"]
        csv_path.write_text("mesh,size,up,fps,name\n" + "\n".join(rows) + "\n")
        assert cli(["--url", base, "batch", str(csv_path), "-o", str(tmp_path / "out")]) == 0
    written = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert written == [f"0002_mesh_{info['id'][:8]}.json", "abs.json", "rel.json"]
    assert "3 succeeded, 0 failed" in capsys.readouterr().out


def test_the_heldout_meshes_are_the_manifests() -> None:
    """The committed held-out files are the bytes bench/fetch_meshes.py extracts (sha256 in
    the manifest), at least 20 of them, in all three upload formats, each with its source."""
    manifest = json.loads((HELDOUT / "heldout.json").read_text())
    meshes = manifest["meshes"]
    assert len(meshes) >= 20 and {m["format"] for m in meshes} == {"obj", "stl", "glb"}
    types = {"obj": "model/obj", "stl": "model/stl", "glb": "model/gltf-binary"}
    for m in meshes:
        data = (HELDOUT / m["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == m["sha256"] and len(data) == m["bytes"], m["name"]
        assert m["source"] in manifest["sources"] and m["path"] and m["licence"]
        assert m["content_type"] == types[m["format"]]
        assert m["up"] in ("y", "z") and 0.015 <= m["size_m"] <= 0.25
    assert sum(m["bytes"] for m in meshes) < 8_000_000
    assert "Held out" in (HELDOUT / "README.md").read_text()


@pytest.mark.usefixtures("objects_route")
def test_the_readmes_mesh_example_runs(policy_dir: Path, tmp_path: Path) -> None:
    """The README's "Your own mesh" commands as printed, with held-out files as mug.stl and
    mug.obj, against a real server; the last line's <id> is the one the upload printed."""
    for fmt in ("stl", "obj"):
        path, _ = _heldout(fmt)
        (tmp_path / f"mug.{fmt}").write_bytes(path.read_bytes())
    lines = [ln.split("  #")[0].strip() for ln in _readme_block("Your own mesh", "sh").splitlines()]
    with running_server(policy_dir, env=_replica_env(tmp_path / "srv")) as base:
        bin_dir = Path(sys.executable).parent
        env = {**os.environ, "MIMICGRASP_URL": base, "PATH": f"{bin_dir}:{os.environ['PATH']}"}
        outputs = []
        for line in lines:
            line = line.replace("localhost:8000", base.removeprefix("http://"))
            if "<id>" in line:
                line = line.replace("<id>", json.loads(outputs[2])["id"])
            run = subprocess.run(
                line, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
            )
            assert run.returncode == 0, (line, run.stderr[-2000:])
            outputs.append(run.stdout)
    assert set(json.loads(outputs[0])) >= {"id", "extents", "hulls"}
    assert (tmp_path / "mug.glb").read_bytes()[:4] == b"glTF"
    assert json.loads(outputs[3])["request"]["object"]["mesh"] == json.loads(outputs[2])["id"]
