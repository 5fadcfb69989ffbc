"""Uploaded meshes (docs/API.md "Meshes"): the canonical form and its id, the hulls, the mesh
form of the object model, the store, and POST /objects over a real app and a real uvicorn."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import mujoco
import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mimicgrasp import wire
from mimicgrasp.core import env, meshes
from mimicgrasp.core.errors import InvalidMeshError, InvalidObjectError, UnknownMeshError
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.mirror import mirror_object
from mimicgrasp.core.objects import EXTENT_MAX_M, EXTENT_MIN_M, ObjectSpec
from mimicgrasp.core.scene import build_scene
from mimicgrasp.server.app import create_app
from mimicgrasp.server.meshstore import MeshStore
from mimicgrasp.server.settings import Settings

from . import glbutil
from .test_server_uvicorn import running_server

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "meshes"
STL, OBJ, GLB = "model/stl", "model/obj", "model/gltf-binary"
# Decompositions here are not timed (bench/meshes.py is): a loaded test machine may be slow.
SLOW = meshes.MeshLimits(decompose_s=600)


def _annulus() -> trimesh.Trimesh:
    """A thick ring: not convex, watertight, 8 x 8 x 5 cm."""
    return trimesh.creation.annulus(r_min=0.02, r_max=0.04, height=0.05)


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box((0.09, 0.05, 0.03))


def _glb(mesh: trimesh.Trimesh) -> bytes:
    return bytes(trimesh.Scene([mesh]).export(file_type="glb"))


def _y_up(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The same solid as a Y-up file holds it (Z up -> Y up: -90 degrees about X)."""
    out = mesh.copy()
    out.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    return out


# -- the canonical form and the id ------------------------------------------------------------


def test_the_same_solid_in_each_format_has_one_id() -> None:
    box = _box()
    stl = meshes.load(box.export(file_type="stl"), STL)
    ascii_stl = meshes.load(box.export(file_type="stl_ascii").encode(), STL)
    obj = meshes.load(_y_up(box).export(file_type="obj").encode(), OBJ)  # default up: y
    glb = meshes.load(_glb(_y_up(box)), GLB)
    assert stl.id == ascii_stl.id == obj.id == glb.id
    assert np.allclose(stl.extents, (0.09, 0.05, 0.03), atol=2e-6)
    assert stl.convex and len(stl.hulls) == 1 and stl.watertight
    # Another size is another mesh; the same size asked again is the same one.
    assert meshes.load(box.export(file_type="stl"), STL, size=0.12).id != stl.id
    assert np.isclose(max(meshes.load(box.export(file_type="stl"), STL, size=0.12).extents), 0.12)


def test_a_real_mesh_has_one_id_in_every_format_and_every_process() -> None:
    """A third-party STL, exported again as OBJ and GLB (Y up), gives the same id, here and
    in a fresh interpreter (nothing of the process enters the digest)."""
    data = (DATA / "pybullet_motor_cover.stl").read_bytes()
    raw = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="stl")
    first = meshes.load(data, STL, size=0.08, limits=SLOW)

    def same(ident: str) -> meshes.MeshAsset | None:  # (an equal id skips the decomposition)
        return first if ident == first.id else None

    ids = {
        first.id,
        meshes.load(_y_up(raw).export(file_type="obj").encode(), OBJ, size=0.08, limits=SLOW, known=same).id,
        meshes.load(_glb(_y_up(raw)), GLB, size=0.08, limits=SLOW, known=same).id,
    }
    code = (
        "import sys; from mimicgrasp.core import meshes; limits = meshes.MeshLimits(decompose_s=600); "
        "print(meshes.load(sys.stdin.buffer.read(), 'model/stl', size=0.08, limits=limits).id)"
    )
    other = subprocess.run([sys.executable, "-c", code], input=data, capture_output=True, check=True)
    assert ids == {other.stdout.decode().strip()}


def test_a_non_convex_mesh_becomes_several_hulls_and_a_convex_one_one() -> None:
    ring = meshes.load(_annulus().export(file_type="stl"), STL, limits=SLOW)
    assert not ring.convex and 2 <= len(ring.hulls) <= meshes.MeshLimits().max_hulls
    # The hulls cover the ring and none fills its hole.
    pts = np.vstack(ring.hulls)
    assert np.allclose(pts.max(axis=0) - pts.min(axis=0), ring.extents, atol=0.004)
    for h in ring.hulls:
        hull = trimesh.convex.convex_hull(h)
        assert not hull.contains([[0.0, 0.0, 0.0]])[0]
    assert len(meshes.load(trimesh.creation.icosphere(radius=0.03).export(file_type="stl"), STL).hulls) == 1


def test_a_decomposition_past_its_time_bound_is_refused() -> None:
    with pytest.raises(InvalidMeshError, match=r"longer than 0\.05 s"):
        meshes.load(_annulus().export(file_type="stl"), STL, limits=meshes.MeshLimits(decompose_s=0.05))


def test_the_stored_form_reads_back_the_same() -> None:
    a = meshes.load(_annulus().export(file_type="stl"), STL, limits=SLOW)
    b = meshes.MeshAsset.from_bytes(a.to_bytes())
    assert b.info() == a.info()
    assert np.array_equal(b.vertices, a.vertices) and np.array_equal(b.faces, a.faces)
    assert all(np.array_equal(x, y) for x, y in zip(a.hulls, b.hulls, strict=True))


def test_wire_and_core_agree_on_meshes() -> None:
    assert set(wire.MESH_MEDIA_TYPES) == set(meshes.MEDIA_TYPES)
    assert wire.MESH_ID_PATTERN == meshes.ID_PATTERN
    assert wire.UP_AXES == meshes.UP_AXES


# -- bad uploads ------------------------------------------------------------------------------


def _glb_without_a_mesh() -> bytes:
    doc = json.dumps({"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{}]})
    js = doc.encode() + b" " * (-len(doc) % 4)
    return struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js)) + struct.pack("<I4s", len(js), b"JSON") + js


def _bad_uploads() -> list[tuple[str, bytes, str, str]]:
    """(case, body, media type, a word the refusal must say)."""
    box_stl = bytes(_box().export(file_type="stl"))
    return [
        ("empty", b"", STL, "empty"),
        ("garbage", b"\x8f\x00 not a mesh at all \xff" * 10, GLB, "glb"),
        ("garbage obj", b"hello, world\nthis is text\n", OBJ, "no triangles"),
        ("truncated", box_stl[: len(box_stl) - 30], STL, "truncated"),
        (
            "nan vertex",
            b"v 0 0 0\nv 0.05 0 0\nv 0 nan 0\nv 0 0 0.05\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n",
            OBJ,
            "NaN",
        ),
        ("infinite vertices", (DATA / "assimp_box_with_infinites.glb").read_bytes(), GLB, "infinite"),
        ("faces past the vertices", b"v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 9\n", OBJ, "index"),
        ("no volume", (DATA / "assimp_triangle.stl").read_bytes(), STL, "volume"),
        ("glb without a mesh", _glb_without_a_mesh(), GLB, "no triangle mesh"),
        (
            "too large after scaling",
            bytes(trimesh.creation.box((1.0, 0.5, 0.5)).export(file_type="stl")),
            STL,
            "size=",
        ),
    ]


@pytest.mark.parametrize(
    ("case", "body", "media", "word"), _bad_uploads(), ids=[c[0] for c in _bad_uploads()]
)
def test_each_bad_upload_is_refused_in_the_core(case: str, body: bytes, media: str, word: str) -> None:
    with pytest.raises(InvalidMeshError, match=f"(?i){word}"):
        meshes.load(body, media)


def test_too_many_faces_are_decimated_to_the_bound() -> None:
    body = trimesh.creation.icosphere(subdivisions=3, radius=0.05).export(file_type="stl")
    a = meshes.load(body, STL, limits=meshes.MeshLimits(max_faces=1000, decompose_s=600))
    assert 900 <= len(a.faces) <= 1000 and a.info()["decimated_from"] == 1280
    assert np.allclose(a.extents, 0.1, atol=0.004) and a.hulls
    assert (
        meshes.load(
            body,
            STL,
            limits=meshes.MeshLimits(max_faces=1000, decompose_s=600),
            known=lambda i: a if i == a.id else None,
        ).id
        == a.id
    )


# -- the mesh form of the object model ---------------------------------------------------------


@pytest.fixture(scope="module")
def ring() -> meshes.MeshAsset:
    asset = meshes.load(_annulus().export(file_type="stl"), STL, limits=SLOW)
    meshes.REGISTRY.put(asset)
    return asset


@pytest.mark.parametrize("orientation", [None, (0.7071068, 0.0, 0.0, 0.7071068), (0.3, 0.2, 0.1, 0.927362)])
def test_a_mesh_rests_on_the_table(ring: meshes.MeshAsset, orientation: tuple[float, ...] | None) -> None:
    obj = ObjectSpec(mesh=ring.id, scale=1.2, orientation=orientation, offset=(0.02, -0.01))
    sc = build_scene(HandSpec(), obj)
    m = sc.model
    assert sc.object_ngeom == len(ring.hulls)
    assert all(
        m.geom_bodyid[g] == sc.object_body for g in range(sc.object_geom, sc.object_geom + sc.object_ngeom)
    )
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    lowest = min(
        float(
            (
                d.geom_xpos[g]
                + m.mesh_vert[
                    m.mesh_vertadr[m.geom_dataid[g]] : m.mesh_vertadr[m.geom_dataid[g]]
                    + m.mesh_vertnum[m.geom_dataid[g]]
                ]
                @ d.geom_xmat[g].reshape(3, 3).T
            )[:, 2].min()
        )
        for g in range(sc.object_geom, sc.object_geom + sc.object_ngeom)
    )
    assert lowest == pytest.approx(0.0, abs=1e-6)
    assert np.allclose(obj.extents, np.asarray(ring.extents) * 1.2)
    assert obj.size == pytest.approx(sorted(obj.extents)[1])
    assert obj.family == "sphere" and obj.size_factor == pytest.approx(obj.size / 0.10)


def test_the_mesh_form_is_checked(ring: meshes.MeshAsset) -> None:
    with pytest.raises(UnknownMeshError, match="not held"):
        ObjectSpec(mesh="0" * 32)
    with pytest.raises(InvalidMeshError, match="32 lowercase hex"):
        ObjectSpec(mesh="../etc/passwd")
    with pytest.raises(InvalidObjectError, match="within"):
        ObjectSpec(mesh=ring.id, scale=0.25)  # a 2 x 2 x 1.25 cm ring: below the limit
    with pytest.raises(InvalidObjectError, match="not size"):
        ObjectSpec(mesh=ring.id, size_xyz=(0.05, 0.05, 0.05))
    assert (
        min(ObjectSpec(mesh=ring.id).extents) >= EXTENT_MIN_M
        and max(ObjectSpec(mesh=ring.id).extents) <= EXTENT_MAX_M
    )


def test_a_mirrored_mesh_is_the_reflected_solid(ring: meshes.MeshAsset) -> None:
    obj = ObjectSpec(mesh=ring.id, orientation=(0.3, 0.2, 0.1, 0.927362), offset=(0.03, 0.0))
    left = mirror_object(obj)
    assert left.mirrored and not mirror_object(left).mirrored
    assert left.half_height == pytest.approx(obj.half_height, abs=1e-9)


def test_the_compiled_step_takes_the_nearest_hull(ring: meshes.MeshAsset) -> None:
    """_step.c against env.sense on a mesh of several hulls: the same numbers, and each
    fingertip's distance is the least over the hulls."""
    state, _ = env.reset(np.random.default_rng(1), ObjectSpec(mesh=ring.id, scale=1.1))
    sc = state.scene
    assert sc.object_ngeom > 1
    actions = np.random.default_rng(3).uniform(-1.0, 2.5, size=(80, N_DOFS))
    touched = 0
    for a in actions:
        res = env.step(state, a, reward=False)
        s = env.sense(sc, state.data)
        for name in ("joint_pos", "tips", "tip_vec", "tip_distance"):
            assert np.allclose(getattr(res.sensed, name), getattr(s, name), rtol=0, atol=1e-12), name
        assert np.array_equal(res.sensed.touching, s.touching)
        assert res.sensed.penetration == pytest.approx(s.penetration, abs=1e-12)
        each = [
            [
                mujoco.mj_geomDistance(sc.model, state.data, t, g, 0.5, None)
                for g in range(sc.object_geom, sc.object_geom + sc.object_ngeom)
            ]
            for t in sc.tip_geom_ids
        ]
        assert np.allclose(s.tip_distance, np.min(each, axis=1), rtol=0, atol=1e-12)
        touched += int(s.touching.any())
    assert touched > 5, "the test needs steps with fingertips on the object"


# -- the store --------------------------------------------------------------------------------


def test_the_store_evicts_the_least_recently_used_by_bytes(tmp_path: Path) -> None:
    assets = [
        meshes.load(trimesh.creation.box((0.03 + 0.01 * k, 0.04, 0.05)).export(file_type="stl"), STL)
        for k in range(3)
    ]
    one = len(assets[0].to_bytes())
    store = MeshStore(tmp_path, max_bytes=int(2.5 * one))
    assert store.put(assets[0]) and store.put(assets[1])
    assert not store.put(assets[0])  # known: now the most recently used
    assert store.put(assets[2])  # over the bound: assets[1] goes
    assert assets[1].id not in store and assets[0].id in store and assets[2].id in store
    assert not (tmp_path / f"{assets[1].id}.npz").exists()
    assert store.bytes <= 2.5 * one
    # Kept across a restart, in the same order of use.
    again = MeshStore(tmp_path, max_bytes=int(2.5 * one))
    assert len(again) == 2 and again.get(assets[0].id) is not None
    assert not list(tmp_path.glob(".tmp-*"))


# -- the server -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def objects_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("objects")


@pytest.fixture(scope="module")
def client(policy_dir: Path, objects_dir: Path) -> Iterator[TestClient]:
    settings = Settings(
        policies=policy_dir, objects_dir=objects_dir, mesh_max_bytes=1 << 20, max_concurrency=2
    )
    with TestClient(create_app(settings)) as c:
        yield c


def _stored(folder: Path) -> set[str]:
    return {p.name for p in folder.glob("*.npz")}


@pytest.mark.parametrize(
    ("case", "body", "media", "word"), _bad_uploads(), ids=[c[0] for c in _bad_uploads()]
)
def test_each_bad_upload_is_a_4xx_problem_and_nothing_is_stored(
    client: TestClient, objects_dir: Path, case: str, body: bytes, media: str, word: str
) -> None:
    before = _stored(objects_dir)
    r = client.post("/objects", content=body, headers={"Content-Type": media})
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert word.lower() in r.json()["detail"].lower()
    assert _stored(objects_dir) == before and not list(objects_dir.glob(".tmp-*"))
    assert client.get("/readyz").status_code == 200


@pytest.mark.parametrize(
    ("headers", "query", "status", "word"),
    [
        ({"Content-Type": "application/json"}, "", 415, "model/stl"),
        ({"Content-Type": "model/stl", "Content-Encoding": "gzip"}, "", 415, "uncompressed"),
        ({"Content-Type": "model/stl"}, "?size=0.5", 422, "size"),
        ({"Content-Type": "model/stl"}, "?size=nan", 422, "size"),
        ({"Content-Type": "model/stl"}, "?up=x", 422, "up"),
        ({"Content-Type": "model/stl"}, "?sise=0.1", 422, "sise"),
        ({"Content-Type": "model/stl"}, "?size=0.1&size=0.2", 422, "more than once"),
    ],
)
def test_a_wrong_type_or_query_is_refused(
    client: TestClient, objects_dir: Path, headers: dict[str, str], query: str, status: int, word: str
) -> None:
    before = _stored(objects_dir)
    r = client.post(f"/objects{query}", content=bytes(_box().export(file_type="stl")), headers=headers)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert word in r.text
    assert _stored(objects_dir) == before


def test_a_body_over_the_limit_is_413(client: TestClient, objects_dir: Path) -> None:
    before = _stored(objects_dir)
    r = client.post("/objects", content=b"solid x\n" + b" " * (1 << 20), headers={"Content-Type": STL})
    assert r.status_code == 413 and "1048576" in r.json()["detail"]
    assert _stored(objects_dir) == before
    assert client.get("/readyz").status_code == 200


def test_an_upload_then_its_repeat_then_its_grasp(client: TestClient, objects_dir: Path) -> None:
    body = bytes(_y_up(_box()).export(file_type="obj").encode())
    first = client.post("/objects?size=0.1", content=body, headers={"Content-Type": OBJ})
    assert first.status_code == 201, first.text
    info = wire.ObjectInfo.model_validate(first.json())
    assert first.headers["location"] == f"/objects/{info.id}"
    assert max(info.extents) == pytest.approx(0.1) and info.hulls == 1 and info.watertight
    assert f"{info.id}.npz" in _stored(objects_dir)
    again = client.post("/objects?size=0.1", content=body, headers={"Content-Type": OBJ})
    assert again.status_code == 200 and again.json() == first.json()
    # The same solid as STL (Z up) is the same mesh: known, 200.
    stl = client.post(
        "/objects?size=0.1", content=bytes(_box().export(file_type="stl")), headers={"Content-Type": STL}
    )
    assert stl.status_code == 200 and stl.json()["id"] == info.id
    got = client.get(f"/objects/{info.id}")
    assert got.status_code == 200 and got.json() == first.json()
    assert client.head(f"/objects/{info.id}").status_code == 200
    r = client.post("/grasp", json={"object": {"mesh": info.id, "scale": 0.9}})
    assert r.status_code == 200, r.text
    assert r.json()["request"]["object"]["mesh"] == info.id
    g = client.get(f"/grasp?mesh={info.id}&format=glb")
    assert g.status_code == 200 and g.content[:4] == b"glTF"


def test_an_unknown_mesh_is_404_of_its_own_type(client: TestClient) -> None:
    unknown = "0123456789abcdef" * 2
    for r in (
        client.get(f"/objects/{unknown}"),
        client.post("/grasp", json={"object": {"mesh": unknown}}),
        client.get(f"/grasp?mesh={unknown}"),
    ):
        assert r.status_code == 404, r.text
        assert r.json()["type"] == wire.UNKNOWN_OBJECT_PROBLEM
        assert unknown in r.json()["detail"]
    r = client.post("/grasp", json={"object": {"mesh": unknown, "shape": "sphere", "scale": 0.75}})
    assert r.status_code == 422 and "exactly one of shape" in r.text


def test_a_restart_keeps_the_store(policy_dir: Path, tmp_path: Path) -> None:
    settings = Settings(policies=policy_dir, objects_dir=tmp_path)
    body = bytes(_box().export(file_type="stl"))
    with TestClient(create_app(settings)) as c:
        ident = c.post("/objects", content=body, headers={"Content-Type": STL}).json()["id"]
    meshes.REGISTRY._assets.pop(ident, None)  # (the process's memory: read from the folder)
    with TestClient(create_app(settings)) as c:
        assert c.get(f"/objects/{ident}").status_code == 200
        assert c.post("/objects", content=body, headers={"Content-Type": STL}).status_code == 200
        assert c.post("/grasp", json={"object": {"mesh": ident}}).status_code == 200


def test_eviction_by_bytes_over_the_api(policy_dir: Path, tmp_path: Path) -> None:
    bodies = [
        bytes(trimesh.creation.box((0.03 + 0.01 * k, 0.04, 0.05)).export(file_type="stl")) for k in range(3)
    ]
    one = len(meshes.load(bodies[0], STL).to_bytes())
    settings = Settings(policies=policy_dir, objects_dir=tmp_path, objects_bytes=max(1 << 20, 0))
    with TestClient(create_app(settings)) as c:
        c.app.state.mimicgrasp.meshes.max_bytes = int(2.5 * one)  # (the setting's floor is 1 MiB)
        ids = [c.post("/objects", content=b, headers={"Content-Type": STL}).json()["id"] for b in bodies]
        assert c.get(f"/objects/{ids[0]}").status_code == 404
        assert all(c.get(f"/objects/{i}").status_code == 200 for i in ids[1:])


# -- real third-party meshes over uvicorn -------------------------------------------------------

REAL = [
    ("pybullet_motor_cover.stl", STL, 0.08, None),
    ("pybullet_mug.obj", OBJ, 0.12, "z"),
    ("assimp_box_textured.glb", GLB, 0.06, None),
]


def _object_extents(glb: bytes) -> np.ndarray:
    doc, binary = glbutil.parse(glb)
    mesh = next(m for m in doc["meshes"] if m["name"] == "object")
    pos = glbutil.accessor(doc, binary, mesh["primitives"][0]["attributes"]["POSITION"])
    return np.asarray(pos.max(axis=0) - pos.min(axis=0))


def test_real_meshes_upload_and_grasp_over_uvicorn(policy_dir: Path, tmp_path: Path) -> None:
    env_ = {"MIMICGRASP_OBJECTS_DIR": str(tmp_path), "MIMICGRASP_MESH_DECOMPOSE_S": "600"}
    with running_server(policy_dir, env=env_) as base:
        for name, media, size, up in REAL:
            query = f"size={size}" + (f"&up={up}" if up else "")
            data = (DATA / name).read_bytes()
            r = httpx.post(
                f"{base}/objects?{query}", content=data, headers={"Content-Type": media}, timeout=120
            )
            assert r.status_code == 201, (name, r.text)
            info = r.json()
            assert max(info["extents"]) == pytest.approx(size, abs=1e-5)
            again = httpx.post(
                f"{base}/objects?{query}", content=data, headers={"Content-Type": media}, timeout=30
            )
            assert again.status_code == 200 and again.json()["id"] == info["id"]
            obj = {"mesh": info["id"]}
            js = httpx.post(f"{base}/grasp", json={"object": obj}, timeout=60)
            assert js.status_code == 200, (name, js.text)
            frames = js.json()["frames"]
            assert np.isfinite(np.asarray(frames["dof"])).all()
            glb = httpx.get(f"{base}/grasp", params={"mesh": info["id"], "format": "glb"}, timeout=60)
            assert glb.status_code == 200 and glb.content[:4] == b"glTF"
            # The GLB draws the user's own mesh, at the asked size, Y up (glTF's frame).
            e = _object_extents(glb.content)
            x, y, z = info["extents"]
            assert np.allclose(sorted(e), sorted([x, y, z]), atol=1e-5), (name, e, info["extents"])
        assert httpx.get(f"{base}/readyz", timeout=5).status_code == 200


def test_the_glb_of_a_mesh_passes_the_validator(client: TestClient, tmp_path: Path) -> None:
    """Khronos' glTF validator on the GLBs of a mesh, right and left hand: no error, no warning;
    the drawn object is the user's surface (its vertex count), not the hulls."""
    validator = ROOT / "web" / "validate.mjs"
    if shutil.which("node") is None or not (ROOT / "web" / "node_modules" / "gltf-validator").exists():
        pytest.fail("the glTF validator is missing: run `make test` (it installs web/ with npm ci)")
    info = client.post(
        "/objects", content=_annulus().export(file_type="stl"), headers={"Content-Type": STL}
    ).json()
    paths = []
    for side in ("right", "left"):
        body = {"object": {"mesh": info["id"], "yaw": 0.3}, "hand": {"side": side}, "fps": 10}
        r = client.post("/grasp", json=body, headers={"Accept": GLB})
        assert r.status_code == 200, r.text
        doc, _ = glbutil.parse(r.content)
        mesh = next(m for m in doc["meshes"] if m["name"] == "object")
        assert doc["accessors"][mesh["primitives"][0]["attributes"]["POSITION"]]["count"] == info["vertices"]
        paths.append(tmp_path / f"{side}.glb")
        paths[-1].write_bytes(r.content)
    out = subprocess.run(
        ["node", str(validator), *map(str, paths)], capture_output=True, text=True, check=False
    )
    reports = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(reports) == len(paths), out.stderr
    for rep in reports:
        assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, rep


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    body=st.one_of(
        st.binary(max_size=400),
        st.builds(
            lambda n, tail: b"\0" * 80 + struct.pack("<I", n) + tail,
            st.integers(0, 9),
            st.binary(max_size=500),
        ),
        st.text(alphabet="vf 0123456789.-e\n/", max_size=300).map(str.encode),
    ),
    media=st.sampled_from([STL, OBJ, GLB]),
)
def test_any_body_is_an_object_or_a_4xx_problem(client: TestClient, body: bytes, media: str) -> None:
    """Arbitrary bytes of each type (raw, binary-STL-shaped, OBJ-like text): a 201/200 with
    finite extents, or a 4xx problem; never a 500, and the server stays ready."""
    r = client.post("/objects", content=body, headers={"Content-Type": media})
    assert r.status_code in (200, 201) or 400 <= r.status_code < 500, r.text
    if r.status_code < 300:
        assert all(np.isfinite(r.json()["extents"]))
    else:
        assert r.headers["content-type"] == "application/problem+json"


# -- rest: a mesh placed where it cannot stay comes to rest first (docs/DESIGN.md "Meshes") ---------


@pytest.fixture(scope="module")
def slab() -> meshes.MeshAsset:
    """A 3 x 5 x 12 cm box as an uploaded mesh (one hull)."""
    asset = meshes.load(trimesh.creation.box(extents=(0.03, 0.05, 0.12)).export(file_type="stl"), STL)
    meshes.REGISTRY.put(asset)
    return asset


def _tilt(deg: float) -> tuple[float, float, float, float]:
    a = np.radians(deg) / 2
    return (float(np.sin(a)), 0.0, 0.0, float(np.cos(a)))  # about world x, (x, y, z, w)


def _turned(q: np.ndarray, p: np.ndarray) -> float:
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q, p)))))))


def test_a_mesh_placed_on_its_edge_topples_first_and_rests_where_the_hand_meets_it(
    slab: meshes.MeshAsset,
) -> None:
    tilted = ObjectSpec(mesh=slab.id, orientation=_tilt(30.0), offset=(0.01, -0.02), yaw=0.4)
    rest = tilted.rest_quat
    assert _turned(rest, tilted.placed_quat) > 45.0  # it fell over onto a face
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, rest)
    faces_down = np.abs(r.reshape(3, 3)[2])  # world up in the box's own axes
    assert faces_down.max() == pytest.approx(1.0, abs=1e-3)  # flat on one face
    # Where it rests: the requested centre, its lowest vertex on the table, and still there.
    assert tuple(tilted.rest_pos[:2]) == (0.01, -0.02)
    assert tilted.rest_pos[2] == pytest.approx(tilted.lowest_below_centre(rest), abs=1e-12)
    scene = build_scene(HandSpec(), tilted)
    d = mujoco.MjData(scene.model)
    adr = scene.object_qpos
    start = d.qpos[adr : adr + 7].copy()
    np.testing.assert_allclose(start[3:], rest, atol=1e-12)
    mujoco.mj_step(scene.model, d, nstep=100)  # 0.4 s: the hand is still far above it
    assert _turned(d.qpos[adr + 3 : adr + 7], start[3:]) < 1.0
    assert np.linalg.norm(d.qpos[adr : adr + 3] - start[:3]) < 2e-3
    # A left hand's is the mirror image of the right hand's, exactly.
    left = mirror_object(tilted)
    np.testing.assert_array_equal(left.rest_quat, rest * np.array([1.0, 1.0, -1.0, -1.0]))
    assert left.half_height == tilted.half_height


def test_a_mesh_that_rests_as_placed_keeps_its_pose_exactly(slab: meshes.MeshAsset) -> None:
    for q in (None, _tilt(90.0), _tilt(3.0)):  # on its end, on its side, 3 degrees off (it settles back)
        obj = ObjectSpec(mesh=slab.id, orientation=q, yaw=0.3)
        turned = _turned(obj.rest_quat, obj.placed_quat)
        if q == _tilt(3.0):
            assert 1.0 < turned < 5.0  # settles flat onto its face
        else:
            np.testing.assert_array_equal(obj.rest_quat, obj.placed_quat)
        assert not obj.rest_quat.flags.writeable


def test_a_toppled_mesh_is_squared_to_by_its_footprint() -> None:
    """Rested off its own axes (a slab whose file turns it 30 degrees about x stands on an edge
    and falls onto a face), the planner squares to the vertical and the footprint's principal
    axes: from above, hand X along the slab's 12 cm and the palm square to its face."""
    from mimicgrasp.core import approach as ap

    box = trimesh.creation.box(extents=(0.03, 0.05, 0.12))
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(30.0), [1.0, 0.0, 0.0]))
    asset = meshes.load(box.export(file_type="stl"), STL)
    meshes.REGISTRY.put(asset)
    fallen = ObjectSpec(mesh=asset.id, yaw=0.4)
    assert _turned(fallen.rest_quat, fallen.placed_quat) > 20.0
    axes = ap._principal_axes(fallen)
    assert np.array_equal(axes[2], [0.0, 0.0, 1.0]) and axes[0][2] == axes[1][2] == 0.0
    assert abs(float(axes[0] @ axes[1])) < 1e-9
    assert 2 * ap._support(fallen, axes[0]) == pytest.approx(0.12, abs=2e-3)  # its length, flat
    best = ap.plan(fallen, HandSpec(), "top")[0]
    assert abs(float(best.rotation[:, 0] @ axes[0])) == pytest.approx(1.0, abs=1e-6)
    assert ap._misalignment(fallen, best.rotation) == pytest.approx(0.0, abs=1e-6)


def test_a_mesh_resting_on_its_own_axes_keeps_them(slab: meshes.MeshAsset) -> None:
    from mimicgrasp.core import approach as ap

    for q in (None, _tilt(30.0)):  # upright, and fallen flat onto a face of the box
        obj = ObjectSpec(mesh=slab.id, orientation=q, yaw=0.4)
        own = ap._own_axes(obj)
        assert all(np.array_equal(a, own[:, i]) for i, a in enumerate(ap._principal_axes(obj)))
