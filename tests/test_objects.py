"""The object model end to end: every form rests on the table at its exact height, renders in
the GLB at its extents, is refused with a 422 naming the field (POST and GET), and the paper's
form simulates as it always did (docs/DESIGN.md "Object model")."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from fastapi.testclient import TestClient

from mimicgrasp import wire
from mimicgrasp.core import objects
from mimicgrasp.core.baselines import ReplayPolicy
from mimicgrasp.core.errors import InvalidObjectError
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.rollout import rollout
from mimicgrasp.core.scene import build_scene
from mimicgrasp.server.service import object_spec

from . import glbutil
from .test_server import client  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]
S2 = math.sqrt(0.5)
ABOUT_X_90 = [S2, 0.0, 0.0, S2]  # (x, y, z, w)
LYING_X = (0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4))  # the paper cylinder's pose

# The sized grid, and a few more: tilted, yawed, off centre, at the limits.
GRID: dict[str, dict[str, Any]] = {
    "box 5x5x12": {"shape": "box", "size": [0.05, 0.05, 0.12]},
    "box 12x7x4": {"shape": "box", "size": [0.12, 0.07, 0.04]},
    "cylinder r3.3 h12 standing": {"shape": "cylinder", "radius": 0.033, "height": 0.12},
    "cylinder r2 h18 lying": {"shape": "cylinder", "radius": 0.02, "height": 0.18, "orientation": ABOUT_X_90},
    "capsule r2 h11": {"shape": "capsule", "radius": 0.02, "height": 0.11},
    "ellipsoid 9x6x5": {"shape": "ellipsoid", "size": [0.09, 0.06, 0.05]},
    "sphere r3": {"shape": "sphere", "radius": 0.03},
    "box tilted 30 deg about y": {
        "shape": "box",
        "size": [0.08, 0.04, 0.03],
        "orientation": [0.0, math.sin(math.pi / 12), 0.0, math.cos(math.pi / 12)],
        "yaw": 0.7,
    },
    "capsule lying, yawed, off centre": {
        "shape": "capsule",
        "radius": 0.015,
        "height": 0.09,
        "orientation": [0.0, S2, 0.0, S2],
        "yaw": -1.2,
        "position": [0.02, -0.03],
    },
    "ellipsoid tumbled": {
        "shape": "ellipsoid",
        "size": [0.10, 0.05, 0.03],
        "orientation": [0.2, -0.3, 0.5, math.sqrt(1 - 0.04 - 0.09 - 0.25)],
    },
    "cylinder tilted 45 deg": {
        "shape": "cylinder",
        "radius": 0.025,
        "height": 0.10,
        "orientation": [math.sin(math.pi / 8), 0.0, 0.0, math.cos(math.pi / 8)],
    },
    "smallest box": {"shape": "box", "size": [0.015, 0.015, 0.015]},
    "largest sphere": {"shape": "sphere", "radius": 0.125},
    "paper cylinder stood up": {"shape": "cylinder", "scale": 0.6, "orientation": [0.0, 0.0, 0.0, 1.0]},
}


TOPPLING = {"box tilted 30 deg about y", "ellipsoid tumbled", "cylinder tilted 45 deg"}


def _spec(body: dict[str, Any]) -> ObjectSpec:
    return object_spec(wire.ObjectRequest.model_validate(body))


def _rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat_wxyz, dtype=np.float64))
    return r.reshape(3, 3)


def _lowest_point(obj: ObjectSpec) -> float:
    """World z of the object's lowest point, from a dense mesh of the compiled geom (an
    independent check of ObjectSpec.half_height's closed forms)."""
    from mimicgrasp.core.objmesh import of_geom

    sc = build_scene(HandSpec(), obj)
    d = mujoco.MjData(sc.model)
    mujoco.mj_kinematics(sc.model, d)
    verts, _, _ = of_geom(int(sc.model.geom_type[sc.object_geom]), sc.model.geom_size[sc.object_geom])
    world = verts @ d.geom_xmat[sc.object_geom].reshape(3, 3).T + d.geom_xpos[sc.object_geom]
    return float(world[:, 2].min())


@pytest.mark.parametrize("name", list(GRID))
def test_every_form_rests_on_the_table(name: str) -> None:
    obj = _spec(GRID[name])
    # The compiled body is where the spec says, and its lowest point is on the table top
    # (the mesh's vertices sample the surface: within a fraction of a millimetre).
    assert obj.rest_pos[2] == pytest.approx(obj.half_height, abs=0.0)
    assert abs(_lowest_point(obj)) < 5e-4, _lowest_point(obj)
    # Frame 0 of a real rollout: the object's centre at half its vertical extent exactly.
    res = rollout(ReplayPolicy(), obj, seed=0, reward=False)
    assert res.trajectory.object_pos[0, 2] == pytest.approx(obj.half_height, abs=1e-9)
    assert res.trajectory.object_pos[0, :2] == pytest.approx(obj.offset, abs=1e-9)
    # Settled under gravity before the hand arrives, a stable pose has not moved by a
    # millimetre (a tilted one rests on an edge and topples, as it would).
    if name not in TOPPLING:
        k = int(0.2 * (len(res.trajectory.object_pos) - 1))
        assert np.linalg.norm(res.trajectory.object_pos[k] - res.trajectory.object_pos[0]) < 1e-3


def test_half_heights_in_closed_form() -> None:
    """The issue's grid by hand: a standing cylinder's half height is h/2, a lying one's r,
    a 90-degree-tilted box's is its half y, an ellipsoid's its half z."""
    assert _spec(GRID["cylinder r3.3 h12 standing"]).half_height == pytest.approx(0.06)
    assert _spec(GRID["cylinder r2 h18 lying"]).half_height == pytest.approx(0.02)
    assert _spec(GRID["capsule r2 h11"]).half_height == pytest.approx(0.055)
    assert _spec(GRID["ellipsoid 9x6x5"]).half_height == pytest.approx(0.025)
    assert _spec({**GRID["box 12x7x4"], "orientation": ABOUT_X_90}).half_height == pytest.approx(0.035)
    tilt = _spec(GRID["cylinder tilted 45 deg"])
    assert tilt.half_height == pytest.approx(0.05 * S2 + 0.025 * S2)


def test_characteristic_size_is_the_middle_extent() -> None:
    assert _spec(GRID["box 12x7x4"]).size == pytest.approx(0.07)
    assert _spec(GRID["cylinder r2 h18 lying"]).size == pytest.approx(0.04)
    assert _spec(GRID["ellipsoid 9x6x5"]).size == pytest.approx(0.06)
    # The paper's form keeps its sizes: sphere diameter, cube edge, cylinder diameter.
    for shape, d1 in objects.SIZE_AT_UNIT_SCALE.items():
        assert ObjectSpec(shape, 0.8).size == d1 * 0.8
        assert sorted(ObjectSpec(shape, 0.8).extents)[1] == pytest.approx(d1 * 0.8)


def test_the_paper_form_is_the_same_simulation() -> None:
    """The paper's form compiles to the model it always did (its geom, pose and size by the
    formulas of METHOD section 4, bit for bit), the policy observes its lambda, and a sized
    sphere of the paper sphere's radius rolls out bit for bit as the paper's form does."""
    for shape, d1 in objects.SIZE_AT_UNIT_SCALE.items():
        for scale, yaw in ((0.3, 0.0), (0.75, 0.4), (1.5, -2.0)):
            obj = ObjectSpec(shape, scale, offset=(0.01, -0.02), yaw=yaw)
            m = build_scene(HandSpec(), obj).model
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")
            half = d1 * scale / 2.0
            length = half * (20.0 / 7.0)
            size = {"sphere": [half, 0, 0], "cube": [half] * 3, "cylinder": [half, length, 0]}[shape]
            quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
            if shape == "cylinder":
                mujoco.mju_mulQuat(
                    quat, quat.copy(), np.array([math.cos(math.pi / 4), 0, math.sin(math.pi / 4), 0])
                )
            assert np.array_equal(m.geom_size[g], size)
            assert np.array_equal(m.body_pos[b], [0.01, -0.02, half])
            assert np.array_equal(m.body_quat[b], quat / np.linalg.norm(quat))
            assert obj.size_factor == scale and obj.size == d1 * scale
    paper, twin = ObjectSpec("sphere", 0.5), ObjectSpec("sphere", radius=0.025)
    assert paper.size_factor == twin.size_factor and paper.half_height == twin.half_height
    a = rollout(ReplayPolicy(), paper, seed=3, reward=False).trajectory
    b = rollout(ReplayPolicy(), twin, seed=3, reward=False).trajectory
    assert np.array_equal(a.dof, b.dof) and np.array_equal(a.object_pos, b.object_pos)
    # The paper's cylinder still lies along world X (across the palm), at its radius.
    cyl = ObjectSpec("cylinder", 1.0)
    axis = _rotation(cyl.rest_quat)[:, 2]
    assert abs(axis[0]) == pytest.approx(1.0) and cyl.half_height == cyl.size / 2
    assert ObjectSpec() == ObjectSpec("sphere", 0.75)


BAD_CORE: list[tuple[dict[str, Any], str]] = [
    ({"shape": "box"}, "size"),
    ({"shape": "box", "size_xyz": (0.05, 0.05, 0.30)}, "size[2]"),
    ({"shape": "box", "size_xyz": (0.05, 0.05)}, "size"),
    ({"shape": "box", "size_xyz": (0.05, 0.05, 0.05), "radius": 0.02}, "radius"),
    ({"shape": "sphere", "scale": 0.5, "radius": 0.02}, "scale"),
    ({"shape": "sphere", "radius": 0.005}, "radius"),
    ({"shape": "cylinder", "radius": 0.02}, "height"),
    ({"shape": "capsule", "radius": 0.03, "height": 0.05}, "height"),
    ({"shape": "cube", "size_xyz": (0.05, 0.05, 0.05)}, "box"),
    ({"shape": "ellipsoid", "size_xyz": (0.05, float("nan"), 0.05)}, "size[1]"),
    ({"shape": "sphere", "radius": 0.03, "orientation": (0.0, 0.0, 0.0, 1.1)}, "orientation"),
    ({"shape": "torus", "radius": 0.03}, "shape"),
]


@pytest.mark.parametrize(("kw", "field"), BAD_CORE)
def test_the_core_refuses_bad_forms_naming_the_field(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(InvalidObjectError, match=r"\b" + field.replace("[", r"\[").replace("]", r"\]")):
        ObjectSpec(**kw)


def test_unit_quaternion_tolerance() -> None:
    q = 1.0 + 0.9e-6
    assert ObjectSpec("box", size_xyz=(0.05,) * 3, orientation=(0.0, 0.0, 0.0, q)).orientation is not None
    with pytest.raises(InvalidObjectError, match="orientation"):
        ObjectSpec("box", size_xyz=(0.05,) * 3, orientation=(0.0, 0.0, 0.0, 1.0 + 2e-6))


# Bad forms on the wire: the request's object, and the field the 422 must name.
BAD_WIRE: list[tuple[dict[str, Any], str, str]] = [
    ({"shape": "box"}, "object", "size"),
    ({"shape": "box", "size": [0.05, 0.05, 0.3]}, "object.size.2", "less than or equal to 0.25"),
    ({"shape": "box", "size": [0.05, 0.05]}, "object.size.2", "Field required"),
    ({"shape": "ellipsoid", "size": [0.01, 0.05, 0.05]}, "object.size.0", "greater than or equal to 0.015"),
    ({"shape": "sphere", "radius": 0.2}, "object.radius", "0.125"),
    ({"shape": "sphere", "radius": 0.03, "height": 0.05}, "object", "not height"),
    ({"shape": "box", "radius": 0.03}, "object", "takes size, not radius"),
    ({"shape": "sphere", "scale": 0.5, "radius": 0.03}, "object", "not both"),
    ({"shape": "cylinder", "radius": 0.03}, "object", "height is missing"),
    ({"shape": "capsule", "radius": 0.03, "height": 0.06}, "object", "2 * radius"),
    ({"shape": "cube", "size": [0.05, 0.05, 0.05]}, "object", "box"),
    (
        {"shape": "box", "size": [0.05, 0.05, 0.05], "orientation": [0, 0, 0, 2]},
        "object.orientation.3",
        "less than or equal to 1.000001",
    ),
    (
        {"shape": "box", "size": [0.05, 0.05, 0.05], "orientation": [0, 0, 0.5, 0.5]},
        "object.orientation",
        "unit",
    ),
    (
        {"shape": "box", "size": [0.05, 0.05, 0.05], "orientation": [0, 0, 1]},
        "object.orientation.3",
        "required",
    ),
    ({"shape": "cylinder", "radius": 0.03, "height": 0.4}, "object.height", "0.25"),
    ({"shape": "torus", "radius": 0.03}, "object.shape", "box"),
]


@pytest.mark.parametrize(("obj", "field", "words"), BAD_WIRE)
def test_bad_forms_are_422_naming_the_field_post(
    client: TestClient,  # noqa: F811
    obj: dict[str, Any],
    field: str,
    words: str,
) -> None:
    r = client.post("/grasp", json={"object": obj})
    assert r.status_code == 422, r.text
    problem = r.json()
    fields = [e["field"] for e in problem["errors"]]
    assert field in fields, problem
    assert words in problem["detail"], problem["detail"]


def _query(obj: dict[str, Any]) -> str:
    parts = []
    for k, v in obj.items():
        parts.append(f"{k}={','.join(str(x) for x in v) if isinstance(v, list) else v}")
    return "&".join(parts)


@pytest.mark.parametrize(("obj", "field", "words"), BAD_WIRE)
def test_bad_forms_are_422_naming_the_field_get(
    client: TestClient,  # noqa: F811
    obj: dict[str, Any],
    field: str,
    words: str,
) -> None:
    r = client.get("/grasp?" + _query(obj))
    assert r.status_code == 422, r.text
    problem = r.json()
    # A scalar parameter is named as the query names it (radius), the rest as in the body.
    names = {e["field"] for e in problem["errors"]} | {"object." + e["field"] for e in problem["errors"]}
    assert field in names, problem
    assert words in problem["detail"], problem["detail"]


def test_get_numbers_that_are_not_numbers_are_422(client: TestClient) -> None:  # noqa: F811
    r = client.get("/grasp?shape=box&size=0.05,abc,0.1")
    assert r.status_code == 422, r.text
    assert "size" in r.json()["detail"] and "comma-separated" in r.json()["detail"]


def test_get_and_post_give_the_same_grasp(client: TestClient) -> None:  # noqa: F811
    obj = GRID["cylinder r2 h18 lying"]
    post = client.post("/grasp", json={"object": obj, "fps": 10})
    get = client.get("/grasp?" + _query(obj) + "&fps=10")
    assert post.status_code == get.status_code == 200, (post.text, get.text)
    assert post.json()["frames"] == get.json()["frames"]
    echoed = post.json()["request"]["object"]
    assert echoed["radius"] == 0.02 and echoed["height"] == 0.18 and echoed["scale"] is None
    assert echoed["orientation"] == pytest.approx(ABOUT_X_90)
    assert post.json()["frames"]["object_pos"][0][2] == pytest.approx(0.02, abs=1e-6)


def test_metrics_by_form(client: TestClient) -> None:  # noqa: F811
    paper = client.post("/grasp", json={"object": {"shape": "sphere", "scale": 0.6}, "fps": 10}).json()
    sized = client.post("/grasp", json={"object": {"shape": "sphere", "radius": 0.03}, "fps": 10}).json()
    # The same sphere in both forms; eta by its size, the paper's unit for the paper's form only.
    assert paper["frames"] == sized["frames"]
    assert paper["metrics"]["eta"] == sized["metrics"]["eta"]
    assert sized["metrics"]["eta_m_per_lambda"] is None
    m = paper["metrics"]
    assert m["eta_m_per_lambda"] == pytest.approx(m["eta"] * 0.06 / 0.6, rel=1e-4, abs=1e-6)


def _object_world_bounds(doc: dict[str, Any], binary: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(own-frame min/max of the object mesh, world z extent at the animation's frame 0)."""
    node = next(n for n in doc["nodes"] if n.get("name") == "object")
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    verts = glbutil.accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    node_id = doc["nodes"].index(node)
    (anim,) = doc["animations"]
    ch = next(
        c for c in anim["channels"] if c["target"]["node"] == node_id and c["target"]["path"] == "rotation"
    )
    x, y, z, w = glbutil.accessor(doc, binary, anim["samplers"][ch["sampler"]]["output"])[0]
    world = verts @ _rotation(np.array([w, x, y, z])).T
    return np.stack([verts.min(axis=0), verts.max(axis=0)]), np.array([world[:, 2].min(), world[:, 2].max()])


@pytest.mark.parametrize("name", [*list(GRID)[:7], "ellipsoid tumbled", "box tilted 30 deg about y"])
def test_the_glb_mesh_has_the_objects_extents(client: TestClient, name: str) -> None:  # noqa: F811
    obj = _spec(GRID[name])
    r = client.post("/grasp", json={"object": GRID[name], "fps": 10}, headers={"Accept": "model/gltf-binary"})
    assert r.status_code == 200, r.text
    doc, binary = glbutil.parse(r.content)
    own, vertical = _object_world_bounds(doc, binary)
    # Own frame: the full extents (an icosphere's poles fall a little short of the radius).
    assert own[1] - own[0] == pytest.approx(obj.extents, abs=1.5e-3)
    assert own[1] == pytest.approx(-own[0], abs=1e-6)
    # Rotated as the animation's first frame: the vertical extent the object rests on.
    assert vertical[1] - vertical[0] == pytest.approx(2 * obj.half_height, abs=1.5e-3)


def test_the_validator_passes_every_form(client: TestClient, tmp_path: Path) -> None:  # noqa: F811
    validator = ROOT / "web" / "validate.mjs"
    if shutil.which("node") is None or not (ROOT / "web" / "node_modules" / "gltf-validator").exists():
        pytest.fail("the glTF validator is missing: run `make test` (it installs web/ with npm ci)")
    paths = []
    for i, obj in enumerate(GRID.values()):
        r = client.post("/grasp", json={"object": obj, "fps": 10}, headers={"Accept": "model/gltf-binary"})
        assert r.status_code == 200, r.text
        paths.append(tmp_path / f"{i}.glb")
        paths[-1].write_bytes(r.content)
    out = subprocess.run(
        ["node", str(validator), *map(str, paths)], capture_output=True, text=True, check=False
    )
    reports = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(reports) == len(paths), out.stderr
    for rep in reports:
        assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, rep


def _core_kwargs(body: dict[str, Any]) -> dict[str, Any]:
    """The wire's object as the core's keywords, without the wire model in between."""
    names = {"size": "size_xyz", "position": "offset"}
    out = {names.get(k, k): tuple(v) if isinstance(v, list) else v for k, v in body.items()}
    return out


@pytest.mark.parametrize("body", [b for b, _, _ in BAD_WIRE], ids=[f for _, f, _ in BAD_WIRE])
def test_the_core_and_the_wire_refuse_the_same_forms(body: dict[str, Any]) -> None:
    with pytest.raises(InvalidObjectError):
        ObjectSpec(**_core_kwargs(body))
    with pytest.raises(ValueError):  # pydantic's ValidationError is one
        wire.ObjectRequest.model_validate(body)


@pytest.mark.parametrize("name", list(GRID))
def test_the_core_and_the_wire_accept_the_same_forms(name: str) -> None:
    direct = ObjectSpec(**_core_kwargs(GRID[name]))
    via_wire = _spec(GRID[name])
    assert direct.half_height == pytest.approx(via_wire.half_height, abs=1e-12)
    assert direct.size == via_wire.size and direct.geom_size == via_wire.geom_size


def test_the_get_form_is_generated_for_every_object_field(client: TestClient) -> None:  # noqa: F811
    """forms.py builds the GET parameters from the wire model: every object field has one,
    the lists as comma-separated text, described as such."""
    params = {
        p["name"]: p for p in client.get("/openapi.json").json()["paths"]["/grasp"]["get"]["parameters"]
    }
    assert set(wire.ObjectRequest.model_fields) <= set(params)
    for name, n in (("size", 3), ("orientation", 4), ("position", 2)):
        assert params[name]["description"].startswith(f"{n} comma-separated numbers"), params[name]


def test_near_unit_orientations_are_one_canonical_request(client: TestClient) -> None:  # noqa: F811
    """Stored normalised, a quaternion 1e-7 off unit length and the exact one are the same
    request: the same bytes, the same ETag (the cache's canonical rounding keeps it valid)."""
    exact = {"shape": "box", "size": [0.06, 0.04, 0.03], "orientation": [S2, 0.0, 0.0, S2]}
    near = {**exact, "orientation": [S2 * (1 + 1e-7), 0.0, 0.0, S2 * (1 + 1e-7)]}
    a = client.post("/grasp", json={"object": exact, "fps": 10})
    b = client.post("/grasp", json={"object": near, "fps": 10})
    assert a.status_code == b.status_code == 200, (a.text, b.text)
    assert a.content == b.content and a.headers["etag"] == b.headers["etag"]


def _unit(*q: float) -> tuple[float, float, float, float]:
    x, y, z, w = np.asarray(q) / np.linalg.norm(q)
    return float(x), float(y), float(z), float(w)


@pytest.mark.parametrize(
    "obj",
    [
        ObjectSpec("box", size_xyz=(0.12, 0.07, 0.04), orientation=_unit(0.2, 0.3, 0.1, 0.9), yaw=-0.3),
        ObjectSpec("capsule", radius=0.02, height=0.11, orientation=_unit(0.0, 1.0, 0.0, 1.0), yaw=0.4),
    ],
    ids=["tilted-box", "lying-capsule"],
)
def test_a_left_hands_object_is_the_right_hands_mirrored(obj: ObjectSpec) -> None:
    """mirror_object reflects an oriented object exactly: its compiled geom's world pose is
    S R S and (-x, y, z) of the original's (docs/API.md "Left hands")."""
    from mimicgrasp.core.mirror import mirror_object

    flip = np.diag([-1.0, 1.0, 1.0])
    poses = []
    for o in (obj, mirror_object(obj)):
        sc = build_scene(HandSpec(), o)
        d = mujoco.MjData(sc.model)
        mujoco.mj_kinematics(sc.model, d)
        g = sc.object_geom
        poses.append((d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(3, 3).copy()))
    (p, r), (pm, rm) = poses
    np.testing.assert_allclose(pm, flip @ p, atol=1e-12)
    np.testing.assert_allclose(rm, flip @ r @ flip, atol=1e-9)
