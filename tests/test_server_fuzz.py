"""Property: over arbitrary request bodies, the service answers 200 with finite numbers or a
4xx problem+json; never a 500, never NaN in a body."""

from __future__ import annotations

import json
import math

from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from .test_server import client  # noqa: F401  (fixture; policy_dir is conftest's)

numbers = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=32),
    st.integers(-10, 10),
    st.booleans(),
    st.text(max_size=3),
    st.none(),
    st.sampled_from([0.25, 0.5, 0.75, 1.0, 1.5]),
)
bodies = st.fixed_dictionaries(
    {
        "object": st.one_of(
            st.fixed_dictionaries(
                {"shape": st.sampled_from(["sphere", "cube", "cylinder", "cone"]), "scale": numbers}
            ),
            numbers,
        )
    },
    optional={
        "hand": st.fixed_dictionaries({"finger_scale": st.one_of(numbers, st.lists(numbers, max_size=6))}),
        "seed": numbers,
        "fps": st.one_of(numbers, st.integers(0, 200)),
        "policy": st.sampled_from(["default", "nope", "../x", ""]),
        "extra": numbers,
    },
)


def _finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    return True


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=bodies)
def test_any_body_gets_200_or_a_4xx_problem(client: TestClient, body: dict[str, object]) -> None:  # noqa: F811
    r = client.post("/grasp", content=json.dumps(body), headers={"Content-Type": "application/json"})
    assert r.status_code == 200 or 400 <= r.status_code < 500, r.text
    if r.status_code == 200:
        assert _finite(r.json())
    else:
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["status"] == r.status_code
