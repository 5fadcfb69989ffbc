"""The cache-hit fast path answers exactly what the app answered, and nothing it should not;
the one cache is keyed canonically and bounded in bytes."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import orjson
import pytest
from fastapi.testclient import TestClient

from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings

from .conftest import metric_value

BODY = orjson.dumps({"object": {"shape": "sphere", "scale": 0.6}, "seed": 11})
JSON = {"Content-Type": "application/json"}


def _hits(c: TestClient) -> float:
    return metric_value(c.get("/metrics").text, "mimicgrasp_cache_hits_total")


def _rollouts(c: TestClient) -> float:
    return metric_value(c.get("/metrics").text, "mimicgrasp_rollouts_total")


@pytest.fixture(scope="module")
def app_client(policy_dir: Path) -> Iterator[TestClient]:
    app = create_app(
        Settings(policies=policy_dir, cache_bytes=8 << 20, cors_origins=["https://game.example"])
    )
    with TestClient(app) as c:
        yield c


def test_a_hit_is_the_first_answer_byte_for_byte(app_client: TestClient) -> None:
    first = app_client.post("/grasp", content=BODY, headers=JSON)
    rollouts, hits = _rollouts(app_client), _hits(app_client)
    again = app_client.post("/grasp", content=BODY, headers=JSON)
    assert first.status_code == again.status_code == 200
    assert again.content == first.content
    for h in ("etag", "content-type", "vary", "cache-control", "content-length"):
        assert again.headers[h] == first.headers[h], h
    assert again.headers["x-request-id"] != first.headers["x-request-id"]
    assert _rollouts(app_client) == rollouts and _hits(app_client) == hits + 1


def test_conditional_hit_is_304(app_client: TestClient) -> None:
    first = app_client.post("/grasp", content=BODY, headers=JSON)
    r = app_client.post("/grasp", content=BODY, headers={**JSON, "If-None-Match": first.headers["etag"]})
    assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == first.headers["etag"]


def test_accept_and_format_choose_separate_entries(app_client: TestClient) -> None:
    js = app_client.post("/grasp", content=BODY, headers=JSON)
    glb = app_client.post("/grasp", content=BODY, headers={**JSON, "Accept": "model/gltf-binary"})
    glb2 = app_client.post("/grasp", content=BODY, headers={**JSON, "Accept": "model/gltf-binary"})
    assert glb.headers["content-type"] == glb2.headers["content-type"] == "model/gltf-binary"
    assert glb.content[:4] == b"glTF" and glb2.content == glb.content and js.content[:1] == b"{"
    bad = app_client.post("/grasp", content=BODY, headers={**JSON, "Accept": "text/csv"})
    assert bad.status_code == 406  # never cached, never served from the cache


def test_errors_are_never_indexed(app_client: TestClient) -> None:
    bad = orjson.dumps({"object": {"shape": "torus", "scale": 0.6}})
    for _ in range(2):
        r = app_client.post("/grasp", content=bad, headers=JSON)
        assert r.status_code == 422 and "torus" in r.json()["detail"]


def test_cors_headers_on_hits(app_client: TestClient) -> None:
    origin = {"Origin": "https://game.example"}
    for _ in range(2):
        r = app_client.post("/grasp", content=BODY, headers={**JSON, **origin})
        assert r.headers["access-control-allow-origin"] == "https://game.example"


def _cube(seed: int) -> bytes:
    return orjson.dumps({"object": {"shape": "cube", "scale": 0.6}, "seed": seed, "attempts": 1})


def test_the_cache_is_bounded_in_bytes(policy_dir: Path) -> None:
    """Room for two JSON answers: a third evicts the least recently used, and the bytes held
    never pass the bound (one rollout an answer: ``attempts`` 1)."""
    with TestClient(create_app(Settings(policies=policy_dir, cache_bytes=1 << 20))) as c:
        one = c.post("/grasp", content=_cube(0), headers=JSON)
        size = len(one.content) + 200  # cache.ENTRY_OVERHEAD
    bound = 2 * size + size // 2
    app = create_app(Settings(policies=policy_dir, cache_bytes=bound))
    with TestClient(app) as c:
        cache = app.state.mimicgrasp.cache
        for seed in range(4):
            assert c.post("/grasp", content=_cube(seed), headers=JSON).status_code == 200
            assert cache.bytes <= bound
        assert len(cache) == 2
        rollouts = _rollouts(c)
        c.post("/grasp", content=_cube(3), headers=JSON)
        c.post("/grasp", content=_cube(0), headers=JSON)
        assert _rollouts(c) == rollouts + 1  # seed 3 a hit, seed 0 evicted long ago


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ({"scale": 0.75}, {"scale": 0.7500000000000001}),
        ({"scale": 0.75, "yaw": 0.0}, {"scale": 0.75, "yaw": -0.0}),
        ({"scale": 0.75, "position": [0.0, 0.01]}, {"scale": 0.75, "position": [-0.0, 0.010000000000000002]}),
        ({"scale": 0.75}, {"scale": 0.75, "position": [0, 0], "yaw": 0}),
    ],
)
def test_equal_requests_share_one_entry(
    app_client: TestClient, a: dict[str, object], b: dict[str, object]
) -> None:
    """-0.0 and 0.0, floats a rounding apart, defaults spelt out or not: one key, one rollout,
    the same bytes (the canonical request is also what is simulated)."""
    first = app_client.post("/grasp", json={"object": {"shape": "sphere", **a}, "seed": 21})
    rollouts = _rollouts(app_client)
    second = app_client.post("/grasp", json={"object": {"shape": "sphere", **b}, "seed": 21})
    assert first.status_code == second.status_code == 200
    assert second.content == first.content and second.headers["etag"] == first.headers["etag"]
    assert _rollouts(app_client) == rollouts
    assert first.json()["request"]["object"]["yaw"] == 0.0


def test_get_and_post_share_one_entry(app_client: TestClient) -> None:
    post = app_client.post("/grasp", json={"object": {"shape": "cylinder", "scale": 0.9}, "seed": 5})
    rollouts = _rollouts(app_client)
    get = app_client.get("/grasp", params={"shape": "cylinder", "scale": "0.90", "seed": "5"})
    assert get.content == post.content and _rollouts(app_client) == rollouts


def test_the_api_key_guards_hits(policy_dir: Path) -> None:
    with TestClient(create_app(Settings(policies=policy_dir, api_key="s3cret"))) as c:
        key = {**JSON, "X-API-Key": "s3cret"}
        assert c.post("/grasp", content=BODY, headers=key).status_code == 200
        assert c.post("/grasp", content=BODY, headers=key).status_code == 200  # a hit
        assert c.post("/grasp", content=BODY, headers={**JSON, "X-API-Key": "wrong"}).status_code == 401
        assert c.post("/grasp", content=BODY, headers=JSON).status_code == 401


def test_every_request_field_is_simulated_or_presentation() -> None:
    """The rollouts' key reads the simulated fields only: a new field must say which it is,
    or answers that differ in it would share (or not share) rollouts by accident."""
    from mimicgrasp.server.cache import PRESENTATION_FIELDS, SIMULATED_FIELDS
    from mimicgrasp.wire import GraspRequest

    assert SIMULATED_FIELDS.isdisjoint(PRESENTATION_FIELDS)
    assert set(GraspRequest.model_fields) == SIMULATED_FIELDS | PRESENTATION_FIELDS


def test_the_rollouts_key_is_the_simulated_request() -> None:
    from mimicgrasp.server.cache import simulation_key
    from mimicgrasp.wire import GraspRequest

    cube = {"shape": "cube", "scale": 0.8}

    def key(policy: str = "p", **fields: object) -> str:
        return simulation_key(GraspRequest.model_validate({"object": cube, **fields}), policy)

    same = [key(), key(fps=60, include_reference=True), key(skeleton="vrm", root="wrist"), key(seed=0)]
    assert len(set(same)) == 1
    differ = [key(seed=1), key(hand={"side": "left"}), key(attempts=1), key(approach="top")]
    assert len({*differ, same[0]}) == 5
    assert key("q") != same[0]
