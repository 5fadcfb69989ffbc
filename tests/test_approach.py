"""Approaches that reach the object (docs/DESIGN.md "Approaches", docs/API.md "Approaches"):
the planner's choices, the table, today's approach bit for bit, K candidates on the server."""

from __future__ import annotations

import math
import types
from collections.abc import Iterator
from pathlib import Path

import httpx
import mujoco
import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient

from mimicgrasp import wire
from mimicgrasp.core import approach as ap
from mimicgrasp.core import env, meshes
from mimicgrasp.core.errors import SimulationDiverged
from mimicgrasp.core.hand import HAND_PRESETS, HandSpec
from mimicgrasp.core.metrics import GraspMetrics
from mimicgrasp.core.objects import SHAPES, ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import (
    CLEAN_PENETRATION_MM,
    best_candidate,
    candidate_rank,
    held_clean,
    rollout,
    until_held,
)
from mimicgrasp.core.scene import build_scene
from mimicgrasp.core.wrist import (
    PALM_DOWN_QUAT,
    WRAP_RADIUS_M,
    WRIST_AXES,
    finger_reach,
    wrist_grasp_pos,
    wrist_offsets,
    wrist_start,
)
from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings

from .test_server_uvicorn import running_server

HAND = HandSpec()
S2 = math.sqrt(0.5)
STANDING_CAN = ObjectSpec("cylinder", radius=0.033, height=0.12)
STANDING_BOX = ObjectSpec("box", size_xyz=(0.05, 0.05, 0.12))
SMALL_BALL = ObjectSpec("sphere", radius=0.03)
DEFAULT_POLICY = Path(__file__).resolve().parents[1] / "policies" / "default.onnx"
# The default shipped before its mesh episodes learned from its own grasps: a real policy whose
# actions break the physics of the unstable_candidate fixture (the default of today does not).
DIVERGING_POLICY = Path(__file__).resolve().parent / "data" / "policies" / "diverging.onnx"


def test_the_wire_offers_the_cores_approaches() -> None:
    assert wire.APPROACHES == ap.APPROACH_KINDS
    assert (wire.CANDIDATES_MIN, wire.CANDIDATES_MAX) == (ap.CANDIDATES_MIN, ap.CANDIDATES_MAX)
    assert wire.ATTEMPTS_DEFAULT == ap.ATTEMPTS_DEFAULT


@pytest.mark.parametrize("obj", [STANDING_CAN, STANDING_BOX], ids=["can", "box"])
def test_a_standing_bottle_is_taken_from_the_side(obj: ObjectSpec) -> None:
    best = ap.plan(obj, HAND)[0]
    assert best.kind == "side" and best.preshape == "wrap"
    r = best.rotation
    assert abs(r[2, 2]) < 1e-9  # the palm faces horizontally
    assert r[:, 0] @ np.array([0.0, 0.0, 1.0]) == pytest.approx(1.0)  # across the palm: the axis
    # The top approach is still offered, ranked below.
    assert [a.kind for a in ap.plan(obj, HAND)].count("top") >= 1
    assert ap.plan(obj, HAND, "top")[0].legacy


def test_a_small_ball_is_taken_from_above() -> None:
    best = ap.plan(SMALL_BALL, HAND)[0]
    assert best.kind == "top" and best.legacy


@pytest.mark.parametrize("yaw", [0.0, 0.6, -1.1])
def test_the_roll_follows_a_lying_capsule(yaw: float) -> None:
    """A capsule lying along world Y, turned about up by ``yaw``: the fingers wrap around its
    axis, which lies across the palm (hand X)."""
    obj = ObjectSpec("capsule", radius=0.02, height=0.11, orientation=(S2, 0.0, 0.0, S2), yaw=yaw)
    axis = ap._own_axes(obj)[:, 2]
    assert abs(axis[2]) < 1e-9
    best = ap.plan(obj, HAND)[0]
    assert best.kind == "top"
    assert abs(best.rotation[:, 0] @ axis) == pytest.approx(1.0, abs=1e-9)
    assert -math.pi / 2 < best.roll <= math.pi / 2


def test_the_paper_forms_keep_todays_approach_but_large_cubes_go_over_an_edge() -> None:
    """From above, palm down, world-aligned, for every paper cell, hand and size: auto's first
    choice and top's; a cube whose faces are at least OVER_EDGE_SPAN of the wrap's width
    from above at 45 degrees to its faces, at today's height and centre."""
    over = 0
    for shape in SHAPES:
        for scale in (0.25, 0.3, 0.474, 0.475, 0.75, 1.0, 1.2, 1.5):
            for hand in HAND_PRESETS.values():
                obj = ObjectSpec(shape, scale)
                span = 2.0 * WRAP_RADIUS_M * finger_reach(hand)
                large_cube = shape == "cube" and obj.size >= ap.OVER_EDGE_SPAN * span
                for kind in ("auto", "top"):
                    a = ap.plan(obj, hand, kind)[0]
                    if not large_cube:
                        assert a.legacy and a.quat == PALM_DOWN_QUAT, (shape, scale, kind)
                        np.testing.assert_array_equal(a.start, wrist_start(obj, hand))
                        continue
                    over += 1
                    assert a.kind == "top" and not a.legacy, (scale, kind)
                    assert abs(abs(a.roll) - math.pi / 4) < 1e-9
                    assert np.allclose(a.rotation[:, 2], [0.0, 0.0, -1.0])  # palm down
                    # the object where today's grasp holds it, in the hand's frame
                    today = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # palm down
                    centre_today = today.T @ (obj.rest_pos - np.array(wrist_grasp_pos(obj, hand)))
                    centre = a.rotation.T @ (obj.rest_pos - np.array(a.grasp_pos))
                    assert np.allclose(centre, centre_today, atol=1e-9), (scale, centre, centre_today)
    assert over > 10
    assert ap.over_edge_rolls(ObjectSpec("cube", 1.2, yaw=0.3), HAND) == pytest.approx(
        (0.3 - math.pi / 4, 0.3 + math.pi / 4)
    )
    assert ap.over_edge_rolls(ObjectSpec("box", size_xyz=(0.12, 0.05, 0.04)), HAND) == ()  # one narrow face
    assert ap.over_edge_rolls(ObjectSpec("sphere", 1.5), HAND) == ()


def test_a_large_box_offers_its_square_poses_after_its_edges() -> None:
    """Over its edges first; then square to its faces (every roll along a horizontal axis),
    each scored as its diagonal is plus SQUARE_OVER_EDGE_COST: the check's fallbacks."""
    for obj, squares in ((ObjectSpec("cube", 1.2), 1), (ObjectSpec("box", size_xyz=(0.12, 0.07, 0.04)), 2)):
        tops = [a for a in ap.plan(obj, HAND) if a.kind == "top"]
        assert tops == list(ap.plan(obj, HAND, "top"))
        edges = [a for a in tops if abs(abs(a.roll) - math.pi / 4) < 1e-9]
        rest = tops[len(edges) :]
        assert edges and tops[: len(edges)] == edges, [a.roll for a in tops]
        assert len(rest) == squares, [a.roll for a in tops]
        for a in rest:
            assert min(abs(math.remainder(a.roll, math.pi / 2)), 1.0) < 1e-9  # square to a face
            assert a.score >= edges[0].score + ap.SQUARE_OVER_EDGE_COST - 1e-6
            assert np.allclose(a.rotation[:, 2], [0.0, 0.0, -1.0])  # palm down
    # a box the rule leaves alone has its square poses alone
    small = ObjectSpec("cube", 0.75)
    assert [a.roll for a in ap.plan(small, HAND, "top")] == [0.0]


def test_a_large_cube_over_an_edge_is_the_cube_turned_under_todays_hand() -> None:
    """The hand turned -45 degrees over a cube is physically the cube turned +45 degrees under
    today's palm-down hand: the same grasp, up to rounding (the scene's frames differ)."""
    policy = OnnxPolicy(Path(__file__).resolve().parents[1] / "policies" / "default.onnx")
    turned_hand = rollout(policy, ObjectSpec("cube", 1.2), seed=4, reward=False)
    assert turned_hand.approach is not None and turned_hand.approach.roll == pytest.approx(-math.pi / 4)
    cube = ObjectSpec("cube", 1.2, yaw=math.pi / 4)
    assert ap.top(cube, HAND).legacy  # its faces at 45 degrees to today's hand already
    turned_cube = rollout(policy, cube, seed=4, reward=False)
    a, b = turned_hand.metrics, turned_cube.metrics
    assert a.hold_success and b.hold_success
    assert a.sim == pytest.approx(b.sim, abs=0.1)
    assert a.lift_mm == pytest.approx(b.lift_mm, abs=5.0)


def _todays_model(hand: HandSpec, obj: ObjectSpec) -> mujoco.MjModel:
    """The scene as it was built before approaches: the mount at wrist_start, palm down, its
    slides along WRIST_AXES."""
    from mimicgrasp.core import scene

    spec = scene.build_spec(hand, obj)
    mount = spec.body("wrist")
    mount.pos, mount.quat = list(wrist_start(obj, hand)), list(PALM_DOWN_QUAT)
    for name, axis in WRIST_AXES.items():
        spec.joint(f"wrist_{name}").axis = list(axis)
    return spec.compile()


@pytest.mark.parametrize(("shape", "scale"), [("sphere", 0.3), ("cube", 0.75), ("cylinder", 1.2)])
def test_top_on_the_paper_cells_is_todays_rollout_bit_for_bit(shape: str, scale: float) -> None:
    obj = ObjectSpec(shape, scale)
    top = ap.plan(obj, HAND, "top")[0]
    sc = build_scene(HAND, obj, top)
    old = _todays_model(HAND, obj)
    for field in ("body_pos", "body_quat", "jnt_axis", "qpos0"):
        np.testing.assert_array_equal(getattr(sc.model, field), getattr(old, field))
    ref_offsets = wrist_offsets(env.load_default_reference().timeline, env.load_default_reference().n_steps)
    pol = OnnxPolicy(DEFAULT_POLICY)
    a = rollout(pol, obj, HAND, seed=5, approach=top)
    b = rollout(pol, obj, HAND, seed=5)
    assert env.reset(np.random.default_rng(0), obj, HAND, approach=top)[0].wrist is ref_offsets
    for name in ("dof", "palm_pos", "object_pos", "object_quat", "penetration"):
        assert getattr(a.trajectory, name).tobytes() == getattr(b.trajectory, name).tobytes()
    assert a.metrics == b.metrics


def _lowest_over_rollout(obj: ObjectSpec, a: ap.Approach) -> tuple[float, float]:
    """m: the lowest point of any hand geom above the table top over a real closed-loop
    rollout of the shipped default policy, and the object's lift (mm)."""
    pol = OnnxPolicy(DEFAULT_POLICY)
    state, obs = env.reset(np.random.default_rng(0), obj, HAND, approach=a, layout=pol.layout)
    sc, d = state.scene, state.data
    lowest = math.inf
    pol.reset()
    while not state.done:
        obs = env.step(state, pol.act(obs), reward=False).obs
        for g in sc.hand_geoms:
            lowest = min(lowest, mujoco.mj_geomDistance(sc.model, d, int(g), sc.table_geom, 1.0, None))
    return lowest, float(d.xpos[sc.object_body][2] - obj.half_height) * 1000.0


CONTACT_TOLERANCE_M = 0.002  # a hand geom resting on the table sinks this far at most

GRID = {
    "can": STANDING_CAN,
    "box": STANDING_BOX,
    "flat box": ObjectSpec("box", size_xyz=(0.12, 0.07, 0.04)),
    "lying rod": ObjectSpec("cylinder", radius=0.02, height=0.18, orientation=(S2, 0.0, 0.0, S2)),
    "capsule": ObjectSpec("capsule", radius=0.02, height=0.11),
    "ellipsoid": ObjectSpec("ellipsoid", size_xyz=(0.09, 0.06, 0.05)),
}


@pytest.mark.parametrize("name", list(GRID))
def test_no_candidate_puts_the_hand_into_the_table(name: str) -> None:
    obj = GRID[name]
    for a in ap.plan(obj, HAND):
        if a.kind == "side":  # planned clear of the table over the reference's motion
            assert ap.lowest_hand_point(HAND, a.quat, a.grasp_pos) >= ap.PALM_CLEARANCE_M - 1e-9
        lowest, _ = _lowest_over_rollout(obj, a)
        assert lowest >= -CONTACT_TOLERANCE_M, (name, a.kind, a.azimuth, a.roll, lowest)


def test_a_side_candidate_too_low_for_the_hand_is_dropped() -> None:
    """A 6 cm ball from the side would put the hand's lower edge into the table, farther
    than the grip allows the wrist to rise: no side approach."""
    assert ap.plan(SMALL_BALL, HAND, "side") == ()
    z_h = np.array([0.0, 1.0, 0.0])
    a = ap._general(
        SMALL_BALL, HAND, "side", np.array([0.0, 0.0, 1.0]), z_h, -math.pi / 2, 0.0, raise_for_table=False
    )
    assert a is not None and ap.lowest_hand_point(HAND, a.quat, a.grasp_pos) < 0.0


# -- the server ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def app_client() -> Iterator[TestClient]:
    # The shipped default policy (real holds and failures); no cache: every answer computed.
    app = create_app(Settings(policies=DEFAULT_POLICY.parent, cache_bytes=0, max_concurrency=2))
    with TestClient(app) as c:
        yield c


def _rank(m: dict[str, object]) -> tuple[bool, bool, float, float]:
    pen = float(m["max_penetration_mm"])  # type: ignore[arg-type]
    clean = bool(m["hold_success"]) and pen <= CLEAN_PENETRATION_MM
    return (not m["hold_success"], not clean, -float(m["sim"]), pen)  # type: ignore[arg-type]


def test_k_candidates_answer_the_best_of_k(app_client: TestClient) -> None:
    body = {"object": {"shape": "box", "size": [0.05, 0.05, 0.12]}, "candidates": 3, "seed": 2}
    r = app_client.post("/grasp", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    cands = out["candidates"]
    planned = ap.plan(STANDING_BOX, HAND)
    assert len(cands) == min(3, len(planned)) == 3
    assert [c["approach"]["kind"] for c in cands] == [a.kind for a in planned[:3]]
    best = min(range(len(cands)), key=lambda k: _rank(cands[k]["metrics"]))
    assert out["metrics"] == cands[best]["metrics"]
    assert out["approach"] == cands[best]["approach"]
    # The frames are the chosen candidate's: the wrist turned as its approach says.
    assert out["frames"]["wrist_quat"][0] == pytest.approx(out["approach"]["wrist_quat"], abs=1e-6)
    # The core's order is the same.
    assert candidate_rank.__doc__ and "held first" in candidate_rank.__doc__


def test_the_json_says_which_approach(app_client: TestClient) -> None:
    r = app_client.post("/grasp", json={"object": {"shape": "cylinder", "radius": 0.033, "height": 0.12}})
    a = r.json()["approach"]
    assert a["kind"] == "side" and a["preshape"] == "wrap"
    assert a["direction"][2] == 0.0 and math.hypot(*a["direction"][:2]) == pytest.approx(1.0)
    assert a["azimuth"] == pytest.approx(math.atan2(-a["direction"][1], -a["direction"][0]), abs=1e-6)
    assert len(r.json()["candidates"]) == 1
    top = app_client.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.75}}).json()
    assert top["approach"]["kind"] == "top" and top["approach"]["direction"] == [0.0, 0.0, -1.0]


def test_same_request_same_bytes_with_candidates_on_threads(app_client: TestClient) -> None:
    body = {"object": {"shape": "cylinder", "radius": 0.02, "height": 0.11}, "candidates": 4, "seed": 9}
    for accept in ("application/json", "model/gltf-binary"):
        a = app_client.post("/grasp", json=body, headers={"accept": accept})
        b = app_client.post("/grasp", json=body, headers={"accept": accept})
        assert a.status_code == b.status_code == 200
        assert a.content == b.content


def test_the_cache_key_holds_the_approach(app_client: TestClient) -> None:
    obj = {"shape": "box", "size": [0.05, 0.05, 0.12]}
    side = app_client.post("/grasp", json={"object": obj, "approach": "side"})
    top = app_client.post("/grasp", json={"object": obj, "approach": "top"})
    assert side.headers["etag"] != top.headers["etag"]
    assert side.json()["approach"]["kind"] == "side" and top.json()["approach"]["kind"] == "top"
    two = app_client.post("/grasp", json={"object": obj, "approach": "side", "candidates": 2})
    assert two.headers["etag"] != side.headers["etag"]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("candidates", 0),
        ("candidates", 9),
        ("approach", "diagonal"),
        ("candidates", 1.5),
        ("attempts", 0),
        ("attempts", 9),
        ("attempts", "two"),
    ],
)
def test_bad_approach_fields_are_422_naming_them(app_client: TestClient, field: str, value: object) -> None:
    post = app_client.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.5}, field: value})
    get = app_client.get("/grasp", params={"shape": "sphere", "scale": "0.5", field: str(value)})
    for r in (post, get):
        assert r.status_code == 422
        assert r.headers["content-type"].startswith("application/problem+json")
        assert [e["field"] for e in r.json()["errors"]] == [field]
        assert r.json()["detail"].startswith(field)


def test_an_unreachable_side_is_a_422_naming_approach(app_client: TestClient) -> None:
    r = app_client.post("/grasp", json={"object": {"shape": "sphere", "radius": 0.03}, "approach": "side"})
    assert r.status_code == 422
    assert r.json()["detail"].startswith("approach")
    assert app_client.get("/readyz").status_code == 200


def test_a_left_hand_takes_the_mirror_image(app_client: TestClient) -> None:
    obj = {"shape": "box", "size": [0.05, 0.05, 0.12], "position": [0.02, 0.01]}
    right = app_client.post("/grasp", json={"object": obj}).json()
    mirrored = {**obj, "position": [-0.02, 0.01]}
    left = app_client.post("/grasp", json={"object": mirrored, "hand": {"side": "left"}}).json()
    ra, la = right["approach"], left["approach"]
    assert la["kind"] == ra["kind"]
    assert la["direction"] == pytest.approx([-ra["direction"][0], *ra["direction"][1:]], abs=1e-6)
    assert la["grasp_pos"] == pytest.approx([-ra["grasp_pos"][0], *ra["grasp_pos"][1:]], abs=1e-6)
    assert left["metrics"] == right["metrics"]


def test_uvicorn_serves_approaches_by_get_and_post(tmp_path: Path) -> None:
    with running_server(DEFAULT_POLICY.parent, env={"MIMICGRASP_CACHE_BYTES": "0"}) as base:
        q = "shape=box&size=0.05,0.05,0.12&approach=side&candidates=4"
        got = httpx.get(f"{base}/grasp?{q}", timeout=60)
        assert got.status_code == 200, got.text
        body = got.json()
        assert body["request"]["approach"] == "side" and body["request"]["candidates"] == 4
        assert body["approach"]["kind"] == "side"
        assert 1 <= len(body["candidates"]) <= 4
        assert all(c["approach"]["kind"] == "side" for c in body["candidates"])
        post = httpx.post(
            f"{base}/grasp",
            content=orjson.dumps(
                {"object": {"shape": "box", "size": [0.05, 0.05, 0.12]}, "approach": "side", "candidates": 4}
            ),
            headers={"content-type": "application/json"},
            timeout=60,
        )
        assert post.status_code == 200 and post.json()["frames"] == body["frames"]
        bad = httpx.get(f"{base}/grasp?shape=sphere&scale=0.5&approach=diagonal", timeout=10)
        assert bad.status_code == 422 and "approach" in bad.json()["detail"]
        # The CLI's flags, over the same server.
        from mimicgrasp.client.cli import main

        out = tmp_path / "box.json"
        argv = ["--url", base, "grasp", "box", "--size", "0.05", "0.05", "0.12", "--approach", "side"]
        assert main([*argv, "--candidates", "4", "-o", str(out)]) == 0
        assert orjson.loads(out.read_bytes())["frames"] == body["frames"]


def test_k_candidates_keep_within_the_worker_bound() -> None:
    """One worker slot: K candidates take turns in it (never two rollouts at once); two
    slots: they share both."""
    body = {"object": {"shape": "box", "size": [0.05, 0.05, 0.12]}, "candidates": 4, "seed": 4}
    for slots in (1, 2):
        app = create_app(Settings(policies=DEFAULT_POLICY.parent, cache_bytes=0, max_concurrency=slots))
        with TestClient(app) as c:
            assert c.post("/grasp", json=body).status_code == 200
            ran = [
                ln
                for ln in c.get("/metrics").text.splitlines()
                if ln.startswith("mimicgrasp_rollouts_total ")
            ]
            assert float(ran[0].split()[1]) == len(ap.plan(STANDING_BOX, HAND)[:4])
            peak = [
                ln
                for ln in c.get("/metrics").text.splitlines()
                if ln.startswith("mimicgrasp_rollouts_in_flight_peak ")
            ]
            assert float(peak[0].split()[1]) == slots


def test_the_glb_is_the_chosen_candidates(app_client: TestClient) -> None:
    from .glbutil import accessor, parse

    body = {"object": {"shape": "cylinder", "radius": 0.033, "height": 0.12}, "candidates": 2}
    as_json = app_client.post("/grasp", json=body).json()
    doc, binary = parse(app_client.post("/grasp", json=body, headers={"accept": "model/gltf-binary"}).content)
    extras = doc["extras"]
    assert extras["approach"] == as_json["approach"]
    assert extras["candidates"] == as_json["candidates"]
    # The wrist's rotation track is the chosen approach's orientation (in the Z-up
    # simulation frame, under the root node's Y-up turn): constant over the clip.
    anim = doc["animations"][0]
    rot = [ch for ch in anim["channels"] if ch["target"]["path"] == "rotation"]
    wrist_track = accessor(doc, binary, anim["samplers"][rot[0]["sampler"]]["output"])
    np.testing.assert_allclose(wrist_track[0], as_json["approach"]["wrist_quat"], atol=1e-6)
    np.testing.assert_allclose(wrist_track, np.tile(wrist_track[0], (len(wrist_track), 1)), atol=1e-6)


def test_the_sdk_takes_approach_and_candidates() -> None:
    from mimicgrasp.client import GraspClient, LocalValidationError

    req = GraspClient.build_request("box", size=(0.05, 0.05, 0.12), approach="side", candidates=4)
    assert (req.approach, req.candidates) == ("side", 4)
    with pytest.raises(LocalValidationError, match="candidates"):
        GraspClient.build_request("sphere", 0.5, candidates=9)
    assert GraspClient.build_request("sphere", 0.5).attempts == wire.ATTEMPTS_DEFAULT
    assert GraspClient.build_request("sphere", 0.5, attempts=1).attempts == 1
    with pytest.raises(LocalValidationError, match="attempts"):
        GraspClient.build_request("sphere", 0.5, attempts=0)
    with pytest.raises(LocalValidationError, match="approach"):
        GraspClient.build_request("sphere", 0.5, approach="diagonal")


def test_an_explicit_palm_down_approach_of_a_large_cube_is_kept() -> None:
    """env.reset builds the scene of the approach it is given: today's palm-down pose where
    top would turn the hand over the cube's edge."""
    cube = ObjectSpec("cube", 1.2)
    square = ap.Approach(
        "top", "wrap", PALM_DOWN_QUAT, tuple(float(v) for v in wrist_grasp_pos(cube, HAND)), (0.0, 0.0, -1.0)
    )
    assert square.legacy and not ap.top(cube, HAND).legacy
    state, _ = env.reset(np.random.default_rng(0), cube, HAND, approach=square)
    assert state.scene.approach == square
    turned, _ = env.reset(np.random.default_rng(0), cube, HAND)
    assert turned.scene.approach == ap.top(cube, HAND)
    assert not np.allclose(state.scene.model.body_quat[1:], turned.scene.model.body_quat[1:])


# A short standing capsule: the planner's two side approaches drop it with the shipped policy,
# its approach from above holds it (docs/DESIGN.md "Approaches", "The physics check").
SHORT_CAPSULE = {"shape": "capsule", "radius": 0.0195, "height": 0.064, "yaw": -0.15}


def _rollouts(c: TestClient) -> float:
    ran = [ln for ln in c.get("/metrics").text.splitlines() if ln.startswith("mimicgrasp_rollouts_total ")]
    return float(ran[0].split()[1])


def test_a_grasp_tries_the_next_approach_while_none_holds() -> None:
    app = create_app(Settings(policies=DEFAULT_POLICY.parent, cache_bytes=0))
    with TestClient(app) as c:
        one = c.post("/grasp", json={"object": SHORT_CAPSULE, "attempts": 1})
        assert one.status_code == 200, one.text
        assert len(one.json()["candidates"]) == 1 and not one.json()["metrics"]["hold_success"]
        assert _rollouts(c) == 1
        r = c.post("/grasp", json={"object": SHORT_CAPSULE})  # the default: up to ATTEMPTS_DEFAULT
        assert r.status_code == 200, r.text
        out = r.json()
        cands = out["candidates"]
        assert 1 < len(cands) <= wire.ATTEMPTS_DEFAULT
        assert _rollouts(c) == 1 + len(cands)
        # In the planner's order, each run because none before it held; the answer is the one that did.
        planned = ap.plan(ObjectSpec("capsule", radius=0.0195, height=0.064, yaw=-0.15), HAND)
        assert [c_["approach"]["score"] for c_ in cands] == [round(a.score, 6) for a in planned[: len(cands)]]
        assert not any(c_["metrics"]["hold_success"] for c_ in cands[:-1])
        assert cands[-1]["metrics"]["hold_success"] and out["metrics"] == cands[-1]["metrics"]
        assert out["approach"] == cands[-1]["approach"] and out["approach"]["kind"] == "top"
        assert cands[0] == one.json()["candidates"][0]  # the first rollout is the same either way
        # K candidates at once, then the rest in turn: the same answer as one at a time.
        two = c.post("/grasp", json={"object": SHORT_CAPSULE, "candidates": 2})
        assert two.json()["candidates"] == cands and two.json()["frames"] == out["frames"]


def test_until_held_stops_at_the_first_that_holds() -> None:
    policy = OnnxPolicy(DEFAULT_POLICY)
    ball = ObjectSpec("sphere", 0.75)
    found = ap.plan(ball, HAND)[:3]
    ran = until_held(lambda a: rollout(policy, ball, HAND, approach=a, reward=False), found)
    assert len(ran) == 1 and ran[0].metrics.hold_success  # from above, held at once
    capsule = ObjectSpec("capsule", radius=0.0195, height=0.064, yaw=-0.15)
    tried = until_held(
        lambda a: rollout(policy, capsule, HAND, approach=a, reward=False), ap.plan(capsule, HAND)[:1]
    )
    assert len(tried) == 1 and not tried[0].metrics.hold_success  # no more to try: what ran
    more = until_held(
        lambda a: rollout(policy, capsule, HAND, approach=a, reward=False), ap.plan(capsule, HAND)[1:4], tried
    )
    assert more[0] is tried[0] and more[-1].metrics.hold_success
    assert not any(r.metrics.hold_success for r in more[:-1])


def _result(hold: bool, sim: float, pen_mm: float) -> types.SimpleNamespace:
    m = GraspMetrics(sim, 0.3, 1.0, True, hold, 5.0, 1.0, 50.0, pen_mm, (1.0,) * 5)
    return types.SimpleNamespace(metrics=m)


def test_a_clean_hold_ranks_before_a_deeper_one() -> None:
    """Held first; among the held, those no deeper than CLEAN_PENETRATION_MM first, even at a
    lower Sim; then Sim, then penetration."""
    deep = _result(True, 0.95, CLEAN_PENETRATION_MM + 0.8)
    clean = _result(True, 0.60, CLEAN_PENETRATION_MM - 0.5)
    dropped = _result(False, 1.0, 0.1)
    assert held_clean(clean.metrics) and not held_clean(deep.metrics) and not held_clean(dropped.metrics)
    assert best_candidate([dropped, deep, clean]) == 2  # type: ignore[list-item]
    assert best_candidate([dropped, deep]) == 1  # type: ignore[list-item]
    assert best_candidate([dropped, deep, clean], limit_mm=math.inf) == 1  # type: ignore[list-item]
    assert candidate_rank(clean) < candidate_rank(deep) < candidate_rank(dropped)  # type: ignore[arg-type]


def test_until_held_runs_on_past_a_hold_deeper_than_the_limit() -> None:
    """A real hold deeper than the check's limit is not where the check stops: the next
    approaches run until one holds within it (or none is left)."""
    policy = OnnxPolicy(DEFAULT_POLICY)
    ball = ObjectSpec("sphere", 0.75)
    found = ap.plan(ball, HAND)[:3]

    def run(a: ap.Approach) -> object:
        return rollout(policy, ball, HAND, approach=a, reward=False)

    first = until_held(run, found)
    assert len(first) == 1 and held_clean(first[0].metrics)  # the premise: held clean at once
    limit = first[0].metrics.max_penetration_mm / 2
    tried = until_held(run, found, limit_mm=limit)
    assert len(tried) > 1 and tried[0].metrics == first[0].metrics
    assert not any(held_clean(r.metrics, limit) for r in tried[:-1])
    assert len(tried) == len(found) or held_clean(tried[-1].metrics, limit)


@pytest.fixture
def unstable_candidate(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[ObjectSpec, ap.Approach]]:
    """A real approach whose physics breaks: a flat procedural mesh (the general task's draw
    999, its 27th object, 1 cm high) with the palm pressed onto its top from above, where the
    fingers close into the table (with DIVERGING_POLICY, seed 1 diverges at control step 97).
    Not one the planner offers; the physics check must survive one that breaks. It breaks
    under implicitfast, the integrator it was found with: the shipped Euler integrator
    (config.SOLVER) holds it and every pressed candidate of that draw's first 60 objects
    together, so these tests build their scenes with implicitfast (real MuJoCo either way)."""
    from dataclasses import replace

    from mimicgrasp.core import scene

    implicitfast = replace(scene.SOLVER, integrator=int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST))
    monkeypatch.setattr(scene, "SOLVER", implicitfast)
    scene.build_scene.cache_clear()
    from mimicgrasp.trainer.config import GENERAL_TASK
    from mimicgrasp.trainer.vecenv import sample_procedural

    rng = np.random.default_rng(999)
    flat = [sample_procedural(rng, GENERAL_TASK, (0.0, 0.0)) for _ in range(27)][-1]
    top = ap.plan(flat, HAND, "top")[-1]
    r = top.rotation
    pressed = ap._general(
        flat, HAND, "top", r[:, 0], r[:, 2], 0.0, top.roll, raise_for_table=False, seat="palm"
    )
    assert pressed is not None
    yield flat, pressed
    scene.build_scene.cache_clear()  # no implicitfast scene outlives the test


def test_the_physics_check_passes_over_a_candidate_whose_physics_breaks(
    unstable_candidate: tuple[ObjectSpec, ap.Approach],
) -> None:
    flat, pressed = unstable_candidate
    policy = OnnxPolicy(DIVERGING_POLICY)

    def run(a: ap.Approach) -> object:
        return rollout(policy, flat, HAND, seed=1, approach=a, reward=False)

    with pytest.raises(SimulationDiverged):  # the premise: this candidate really breaks
        run(pressed)
    planned = ap.plan(flat, HAND)[0]
    tried = until_held(run, [pressed, planned])
    assert len(tried) == 1 and tried[0].approach == planned  # the next one's answer, not an error
    assert until_held(run, [pressed], tried) == tried
    with pytest.raises(SimulationDiverged):  # nothing simulated: the error stands
        until_held(run, [pressed])


def test_a_grasp_answers_when_one_candidate_breaks(
    unstable_candidate: tuple[ObjectSpec, ap.Approach], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The server with the breaking candidate first in the planner's order: one at a time and
    K at once, the answer is the next candidate's; only all broken is the 500 it was."""
    from mimicgrasp.server import routes

    flat, pressed = unstable_candidate
    planned = ap.plan(flat, HAND)
    monkeypatch.setattr(routes, "approaches", lambda req: (pressed, *planned))
    body = {"object": {"mesh": flat.mesh, "yaw": flat.yaw}, "seed": 1, "attempts": 2, "policy": "diverging"}
    app = create_app(Settings(policies=DIVERGING_POLICY.parent, cache_bytes=0, objects_dir=tmp_path))
    with TestClient(app) as c:
        # the server holds the procedural mesh as it holds an upload (its hulls are its own)
        assert app.state.mimicgrasp.meshes.put(meshes.REGISTRY.get(flat.mesh))
        for k in (1, 2):
            r = c.post("/grasp", json={**body, "candidates": k})
            assert r.status_code == 200, r.text
            cands = r.json()["candidates"]
            assert [x["approach"]["score"] for x in cands] == [round(planned[0].score, 6)]
        assert _rollouts(c) == 4  # the broken ones count: each ran
        broken = c.post("/grasp", json={**body, "attempts": 1})
        assert broken.status_code == 500 and "diverged" in broken.json()["detail"]


# -- nudged seats: the physics check's last resort -----------------------------------------

# Per-finger hand B of the report (a long thumb, a short ring finger): the planner's
# approaches drop its 7.5 cm ball with the shipped default, a nudged seat holds it.
HAND_B = (1.25, 0.9, 1.1, 0.8, 1.0)


def test_candidates_are_the_plan_then_its_tops_nudged() -> None:
    ball = ObjectSpec("sphere", 0.75)
    planned = ap.plan(ball, HAND)
    found = ap.candidates(ball, HAND)
    tops = [a for a in planned if a.kind == "top"]
    assert found[: len(planned)] == planned and all(a.nudge == (0.0, 0.0) for a in planned)
    assert len(found) == len(planned) + len(tops) * len(ap.NUDGE_DIRECTIONS)
    for k, a in enumerate(found[len(planned) :]):
        base, (dx, dy) = (
            tops[k // len(ap.NUDGE_DIRECTIONS)],
            ap.NUDGE_DIRECTIONS[k % len(ap.NUDGE_DIRECTIONS)],
        )
        assert a.nudge == pytest.approx((ap.NUDGE_M * dx, ap.NUDGE_M * dy))
        # The object's centre in the hand frame moves by the nudge; nothing else changes.
        moved = a.rotation.T @ (ball.rest_pos - np.array(a.grasp_pos))
        planned_seat = base.rotation.T @ (ball.rest_pos - np.array(base.grasp_pos))
        assert moved - planned_seat == pytest.approx([*a.nudge, 0.0], abs=1e-12)
        assert (a.kind, a.preshape, a.quat, a.direction, a.seat) == (
            base.kind,
            base.preshape,
            base.quat,
            base.direction,
            base.seat,
        )
        assert a.as_dict()["nudge"] == pytest.approx(list(a.nudge))
    # The trainer's draws are the planner's alone; a side request nudges nothing.
    assert ap.candidates(STANDING_CAN, HAND, "side") == ap.plan(STANDING_CAN, HAND, "side")
    # A large box's tops are turned over its edges: their nudges move the seat in the turned palm.
    cube = ObjectSpec("cube", 1.2)
    tops = list(ap.plan(cube, HAND, "top"))
    nudged = ap.candidates(cube, HAND, "top")[len(tops) :]
    assert any(not a.legacy for a in nudged) and len(nudged) == len(tops) * len(ap.NUDGE_DIRECTIONS)
    for k, a in enumerate(nudged):
        base = tops[k // len(ap.NUDGE_DIRECTIONS)]
        moved = a.rotation.T @ (cube.rest_pos - np.array(a.grasp_pos))
        planned_seat = base.rotation.T @ (cube.rest_pos - np.array(base.grasp_pos))
        assert a.quat == base.quat and moved - planned_seat == pytest.approx([*a.nudge, 0.0], abs=1e-12)


def test_a_nudged_seat_builds_its_own_scene() -> None:
    """env.reset places the palm where the nudged approach says, not where today's top does
    (a palm-down approach is not today's because it is palm down)."""
    ball = ObjectSpec("sphere", 0.75)
    a = ap.candidates(ball, HAND, "top")[1]
    assert a.legacy and a.nudge != (0.0, 0.0)
    state, _ = env.reset(np.random.default_rng(0), ball, HAND, approach=a)
    today, _ = env.reset(np.random.default_rng(0), ball, HAND)
    assert state.scene.approach == a and today.scene.approach == ap.top(ball, HAND)
    wrist = mujoco.mj_name2id(state.scene.model, mujoco.mjtObj.mjOBJ_BODY, "wrist")
    shift = state.scene.model.body_pos[wrist] - today.scene.model.body_pos[wrist]
    assert shift == pytest.approx(-(a.rotation[:, :2] @ np.array(a.nudge)), abs=1e-12)


def test_a_grasp_tries_a_nudged_seat_where_no_planned_approach_holds() -> None:
    app = create_app(Settings(policies=DEFAULT_POLICY.parent, cache_bytes=0))
    body = {"object": {"shape": "sphere", "scale": 0.75}, "hand": {"finger_scale": list(HAND_B)}}
    with TestClient(app) as c:
        r = c.post("/grasp", json=body)
        assert r.status_code == 200, r.text
        out = r.json()
    cands = out["candidates"]
    planned = ap.plan(ObjectSpec("sphere", 0.75), HandSpec.from_scale(HAND_B))
    assert len(cands) > len(planned)
    assert not any(c["metrics"]["hold_success"] for c in cands[: len(planned)])
    assert all(c["approach"]["nudge"] == [0.0, 0.0] for c in cands[: len(planned)])
    assert out["metrics"]["hold_success"] and out["approach"] == cands[-1]["approach"]
    assert out["approach"]["kind"] == "top" and out["approach"]["nudge"] != [0.0, 0.0]
