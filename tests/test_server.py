"""The grasp service in process (Starlette's TestClient runs the real app and lifespan)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from mimicgrasp import wire
from mimicgrasp.core import hand as hand_mod
from mimicgrasp.core import objects
from mimicgrasp.core.joints import DOF_NAMES, FINGERS, JOINT_NAMES
from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings

from .conftest import metric_value


@pytest.fixture(scope="module")
def client(policy_dir: Path) -> Iterator[TestClient]:
    app = create_app(Settings(policies=policy_dir, max_concurrency=2, cache_bytes=8 << 20))
    with TestClient(app) as c:
        yield c


def test_wire_limits_are_the_cores() -> None:
    assert wire.SHAPES == objects.SHAPES
    assert wire.ALL_SHAPES == objects.ALL_SHAPES
    assert wire.SIZE_FIELDS == objects.SIZE_FIELDS
    assert (wire.EXTENT_MIN_M, wire.EXTENT_MAX_M) == (objects.EXTENT_MIN_M, objects.EXTENT_MAX_M)
    assert wire.UNIT_QUAT_TOLERANCE == objects.UNIT_QUAT_TOLERANCE
    shape = wire.ObjectRequest.model_fields["shape"].annotation.__args__[0]  # (Literal[...] | None)
    assert set(shape.__args__) == set(objects.ALL_SHAPES)
    assert wire.EXTENT_MIN_M == objects.EXTENT_MIN_M and objects.MESH not in objects.ALL_SHAPES
    assert (wire.SCALE_MIN, wire.SCALE_MAX) == (objects.SCALE_MIN, objects.SCALE_MAX)
    assert (wire.FINGER_SCALE_MIN, wire.FINGER_SCALE_MAX) == (
        hand_mod.FINGER_SCALE_MIN,
        hand_mod.FINGER_SCALE_MAX,
    )
    assert wire.MAX_OFFSET_M == objects.MAX_OFFSET_M
    assert wire.FINGERS == FINGERS


def test_grasp_json(client: TestClient) -> None:
    r = client.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.75}, "fps": 30})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["joint_names"] == list(JOINT_NAMES) and body["dof_names"] == list(DOF_NAMES)
    fr = body["frames"]
    n = len(fr["time"])
    assert n == 3.6 * 30 + 1 and fr["time"][0] == 0.0
    assert np.all(np.diff(fr["time"]) > 0)
    assert np.array(fr["dof"]).shape == (n, 20)
    assert np.array(fr["euler"]).shape == (n, 15, 3)
    q = np.array(fr["joint_quat"])
    assert q.shape == (n, 15, 4) and np.allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-5)
    assert np.all(np.sum(q[1:] * q[:-1], axis=-1) >= 0)  # hemisphere-continuous
    m = body["metrics"]
    assert 0 <= m["sim"] <= 1 and m["sim"] > 0.9  # the zero-correction policy replays the reference
    assert set(m["fingertip_contacts"]) == {"thumb", "index", "middle", "ring", "little"}
    assert body["policy"]["name"] == "default" and len(body["policy"]["sha256"]) == 64
    assert r.headers["content-type"] == "application/json" and r.headers["etag"]


def test_identical_requests_are_byte_identical_and_cached(client: TestClient) -> None:
    req = {"object": {"shape": "cube", "scale": 0.6}, "seed": 3}
    a = client.post("/grasp", json=req)
    b = client.post("/grasp", json=req)
    assert a.content == b.content and a.headers["etag"] == b.headers["etag"]
    r = client.post("/grasp", json=req, headers={"If-None-Match": a.headers["etag"]})
    assert r.status_code == 304 and r.content == b""
    g = client.get("/grasp", params={"shape": "cube", "scale": 0.6, "seed": 3})
    assert g.status_code == 200 and g.json()["metrics"] == a.json()["metrics"]


def test_reference_on_request(client: TestClient) -> None:
    r = client.post(
        "/grasp", json={"object": {"shape": "sphere", "scale": 0.5}, "include_reference": True, "fps": 10}
    )
    ref = r.json()["reference"]
    assert np.array(ref["dof"]).shape == (len(ref["time"]), 20)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"object": {"shape": "torus", "scale": 0.75}}, "object.shape"),
        ({"object": {"shape": "sphere", "scale": 5}}, "object.scale"),
        ({"object": {"shape": "sphere", "scale": True}}, "object.scale"),
        ({"object": {"shape": "sphere", "scale": "0.7"}}, "object.scale"),
        ({"object": {"shape": "sphere", "scale": 0.7}, "hand": {"finger_scale": 3.0}}, "hand.finger_scale"),
        (
            {"object": {"shape": "sphere", "scale": 0.7}, "hand": {"finger_scale": [1, 1]}},
            "hand.finger_scale",
        ),
        ({"object": {"shape": "sphere", "scale": 0.7}, "fps": 1000}, "fps"),
        ({"object": {"shape": "sphere", "scale": 0.7}, "colour": "red"}, "colour"),
        ({"object": {"shape": "sphere", "scale": 0.7}, "policy": "../../etc/passwd"}, "policy"),
        ({}, "object"),
    ],
)
def test_client_mistakes_are_422_problems(client: TestClient, body: dict[str, object], field: str) -> None:
    r = client.post("/grasp", json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    p = r.json()
    assert p["status"] == 422 and field in p["detail"]
    assert any(e["field"].startswith(field) for e in p["errors"])


@pytest.mark.parametrize(
    "raw",
    [
        b'{"object": {"shape": "sphere", "scale": NaN}}',
        b'{"object": {"shape": "sphere", "scale": Infinity}}',
        b"{not json",
        # Past 64 bits: valid JSON that the error body must still be able to quote.
        b'{"object": {"shape": "sphere", "scale": 0.7}, "seed": 492986981414224513596643082240}',
        b'{"object": {"shape": "sphere", "scale": 0.7}, "seed": -36893488147419103232}',
    ],
)
def test_nan_infinity_and_garbage_are_422_not_500(client: TestClient, raw: bytes) -> None:
    r = client.post("/grasp", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["status"] == 422


def test_media_types_sizes_and_unknown_policy(client: TestClient) -> None:
    ok = {"object": {"shape": "sphere", "scale": 0.7}}
    assert (
        client.post("/grasp", content=b"shape=sphere", headers={"Content-Type": "text/plain"}).status_code
        == 415
    )
    big = b'{"object": {"shape": "sphere", "scale": 0.7}, "policy": "' + b"a" * 20000 + b'"}'
    assert client.post("/grasp", content=big, headers={"Content-Type": "application/json"}).status_code == 413
    r = client.post("/grasp", json={**ok, "policy": "nosuch"})
    assert r.status_code == 404 and "nosuch" in r.json()["detail"]
    r = client.post("/grasp", json=ok, headers={"Accept": "text/html"})
    assert r.status_code == 406 and r.headers["vary"] == "Accept"
    assert client.get("/grasp", params={"shape": "sphere", "scale": 0.7, "format": "xml"}).status_code == 406


def test_ops_endpoints(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["policies"] == ["default"]  # broken.onnx refused
    pols = client.get("/policies").json()["policies"]
    assert [p["name"] for p in pols] == ["default"] and pols[0]["card"] == "# card\n"
    assert pols[0]["metadata"]["obs_layout_hash"]
    client.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.7}})
    text = client.get("/metrics").text
    for name in (
        "mimicgrasp_requests_total",
        "mimicgrasp_rollouts_total",
        "mimicgrasp_cache_hits_total",
        "mimicgrasp_request_seconds_bucket",
        "mimicgrasp_rejections_total",
    ):
        assert name in text
    assert client.get("/openapi.json").json()["paths"]["/grasp"]["post"]


def test_api_key(policy_dir: Path) -> None:
    app = create_app(Settings(policies=policy_dir, api_key="s3cret"))
    with TestClient(app) as c:
        assert c.get("/policies").status_code == 401
        assert c.get("/policies", headers={"X-API-Key": "wrong"}).status_code == 401
        assert c.get("/policies", headers={"X-API-Key": "s3cret"}).status_code == 200
        assert c.get("/healthz").status_code == 200


def test_object_position_and_yaw(client: TestClient) -> None:
    body = {"object": {"shape": "cube", "scale": 0.6, "position": [0.02, -0.01], "yaw": 0.5}}
    r = client.post("/grasp", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["frames"]["object_pos"][0][:2] == pytest.approx([0.02, -0.01], abs=1e-6)
    bad = client.post("/grasp", json={"object": {"shape": "cube", "scale": 0.6, "position": [0.5, 0]}})
    assert bad.status_code == 422 and "object.position" in bad.json()["detail"]


def test_overload_is_503_with_retry_after_and_the_bound_holds(policy_dir: Path) -> None:
    """Four times capacity at once: the rest are refused fast, nothing is lost or garbled."""
    import asyncio
    import time

    import httpx

    app = create_app(Settings(policies=policy_dir, max_concurrency=1, max_queue=1, cache_bytes=0))

    async def run() -> list[tuple[int, float, httpx.Response]]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://t", timeout=60) as c:

                async def one(k: int) -> tuple[int, float, httpx.Response]:
                    t0 = time.perf_counter()
                    r = await c.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.7}, "seed": k})
                    return k, time.perf_counter() - t0, r

                out = await asyncio.gather(*(one(k) for k in range(8)))
                metrics = (await c.get("/metrics")).text
        assert metric_value(metrics, "mimicgrasp_rollouts_in_flight_peak") <= 1.0
        return list(out)

    results = asyncio.run(run())
    codes = sorted(r.status_code for _, _, r in results)
    assert set(codes) <= {200, 503} and codes.count(200) >= 2 and 503 in codes
    # The last admitted request waited for the one before it; a refusal waits for none (an
    # absolute bound flaked at 0.36 s on a loaded 2-core machine).
    waited = max(elapsed for _, elapsed, r in results if r.status_code == 200)
    for _, elapsed, r in results:
        if r.status_code == 503:
            assert r.headers["retry-after"] == "1" and r.json()["status"] == 503
            assert elapsed < waited / 2, (
                elapsed,
                waited,
                sorted((round(e, 3), r.status_code) for _, e, r in results),
            )
        else:
            assert r.json()["metrics"]["sim"] >= 0.0  # complete, parseable


def test_the_time_limit_stops_the_rollout_itself(policy_dir: Path) -> None:
    """A grasp past request_timeout_s is a 503 + Retry-After, and its rollout thread stops at
    the deadline instead of running on: the slot is free for the next request."""
    import time

    app = create_app(Settings(policies=policy_dir, request_timeout_s=0.02, cache_bytes=0, max_concurrency=1))
    with TestClient(app) as c:
        t0 = time.perf_counter()
        r = c.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.7}})
        elapsed = time.perf_counter() - t0
        assert r.status_code == 503 and r.json()["title"] == "Timed out"
        assert r.headers["retry-after"] == "1" and "0.02 s" in r.json()["detail"]
        metrics = c.get("/metrics").text
        assert "mimicgrasp_rollouts_in_flight 0.0" in metrics
        assert "mimicgrasp_rollouts_total 0.0" in metrics
    # A whole episode is 180 control steps; stopping at the deadline takes a few of them.
    full = Settings(policies=policy_dir, cache_bytes=0)
    with TestClient(create_app(full)) as c:
        t0 = time.perf_counter()
        assert c.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.7}}).status_code == 200
        whole = time.perf_counter() - t0
    assert elapsed < whole, (elapsed, whole)


def test_docs_and_redoc_load_their_assets_from_the_package(client: TestClient) -> None:
    """Offline: every script and stylesheet /docs and /redoc name is served by this server
    (no CDN), and is the real bundle."""
    import re

    for page, wanted in (
        ("/docs", {"swagger-ui-bundle.js", "swagger-ui.css"}),
        ("/redoc", {"redoc.standalone.js"}),
    ):
        html = client.get(page).text
        urls = re.findall(r'(?:src|href)="([^"]+)"', html) + re.findall(r"url: '([^']+)'", html)
        assets = [u for u in urls if not u.startswith("data:")]
        assert assets and all(u.startswith("/") and not u.startswith("//") for u in assets), assets
        assert wanted <= {u.rsplit("/", 1)[-1] for u in assets}, assets
        for url in assets:
            r = client.get(url)
            assert r.status_code == 200 and len(r.content) > 1000, url
        assert "https://" not in html, html


def test_routes_read_the_state_through_dependencies(policy_dir: Path) -> None:
    """The routes reach policies only through their dependencies: overriding one (as a
    loading server would be) turns /grasp and /policies into 503 Not ready, /healthz stays."""
    from mimicgrasp.server.errors import ServiceError
    from mimicgrasp.server.routes import registry

    def loading() -> None:
        raise ServiceError(503, "Not ready", "policies are still loading", {"Retry-After": "1"})

    app = create_app(Settings(policies=policy_dir, cache_bytes=0))
    app.dependency_overrides[registry] = loading
    with TestClient(app) as c:
        for r in (c.post("/grasp", json={"object": {"shape": "cube", "scale": 0.5}}), c.get("/policies")):
            assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
            assert r.json()["title"] == "Not ready"
        assert c.get("/healthz").status_code == 200
