"""Uploaded meshes (docs/DESIGN.md "Meshes"): the time of a non-convex mesh's convex
decomposition (CoACD, in its child process on one thread: wall clock and that child's own
CPU seconds, which a loaded machine does not inflate), the time a repeat upload is answered
in (over the real app in process: the same bytes, and the same solid in another format),
and what a policy does on a few uploaded meshes (hold, Sim, penetration).

Targets (issue 18): a 20k-face non-convex mesh decomposed within 15 s of one core; a repeat
upload answered within 50 ms. A benchmark, not a timed test.

Run: .venv/bin/python bench/meshes.py [--policy policies/default.onnx] [--repeats 20]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from fastapi.testclient import TestClient

from mimicgrasp.core import meshes
from mimicgrasp.core.meshes import MeshLimits
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import rollout
from mimicgrasp.server.app import create_app
from mimicgrasp.server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "meshes"


def torus_20k() -> trimesh.Trimesh:
    """A non-convex test solid of 20 480 faces: a torus 11 x 11 x 3 cm."""
    return trimesh.creation.torus(0.04, 0.015, major_sections=160, minor_sections=64)


def child_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def decomposition(mesh: trimesh.Trimesh) -> tuple[float, float, int]:
    """Wall and child CPU seconds of one decomposition, and its number of hulls."""
    asset = meshes.load(mesh.export(file_type="stl"), "model/stl", limits=MeshLimits(decompose_s=600))
    t0, c0 = time.perf_counter(), child_cpu_s()
    hulls = meshes.decompose(asset.vertices, asset.faces, MeshLimits(decompose_s=600))
    return time.perf_counter() - t0, child_cpu_s() - c0, len(hulls)


def repeat_uploads(policies: Path, body: bytes, other: bytes, repeats: int) -> dict[str, float]:
    """Median ms of a repeat upload over the app in process (the same bytes; the same solid
    in another format), after a first upload that decomposes it."""
    with tempfile.TemporaryDirectory() as folder:
        settings = Settings(policies=policies, objects_dir=Path(folder), mesh_decompose_s=600)
        with TestClient(create_app(settings)) as c:
            t0 = time.perf_counter()
            first = c.post("/objects?size=0.11", content=body, headers={"Content-Type": "model/stl"})
            first_s = time.perf_counter() - t0
            if first.status_code != 201:
                raise SystemExit(f"first upload: {first.status_code} {first.text}")
            out = {"first upload, s": first_s}
            for name, data, kind, query in (
                ("same bytes", body, "model/stl", "?size=0.11"),
                ("same solid as OBJ", other, "model/obj", "?size=0.11&up=z"),
            ):
                times = []
                for _ in range(repeats):
                    t = time.perf_counter()
                    r = c.post(f"/objects{query}", content=data, headers={"Content-Type": kind})
                    times.append(time.perf_counter() - t)
                    if r.status_code != 200 or r.json()["id"] != first.json()["id"]:
                        raise SystemExit(f"repeat ({name}): {r.status_code} {r.text[:200]}")
                # The first: read and canonicalised (no decomposition); the rest: by its bytes.
                out[f"repeat, {name}, first, ms"] = 1000 * times[0]
                out[f"repeat, {name}, ms (median of {repeats})"] = 1000 * statistics.median(times)
            return out


REAL = [
    ("pybullet_mug.obj", "model/obj", 0.12, "z"),
    ("pybullet_motor_cover.stl", "model/stl", 0.08, None),
    ("assimp_box_textured.glb", "model/gltf-binary", 0.06, None),
]


def policy_on_meshes(policy: OnnxPolicy, episodes: int) -> None:
    print("\npolicy on uploaded meshes (seeds 0..n-1):")
    print(f"{'mesh':34s} {'hulls':>5s} {'hold':>6s} {'Sim':>6s} {'eta':>6s} {'pen mm':>7s}")
    cases = [(name, (DATA / name).read_bytes(), kind, size, up) for name, kind, size, up in REAL]
    ring = trimesh.creation.annulus(r_min=0.02, r_max=0.04, height=0.05)
    cases.append(("ring 8x8x5 cm (made here)", ring.export(file_type="stl"), "model/stl", None, None))
    for name, data, kind, size, up in cases:
        asset = meshes.load(data, kind, size, up, MeshLimits(decompose_s=600))
        meshes.REGISTRY.put(asset)
        res = [
            rollout(policy, ObjectSpec(mesh=asset.id), seed=s, reward=False).metrics for s in range(episodes)
        ]
        hold = sum(m.hold_success for m in res) / len(res)
        sim = float(np.mean([m.sim for m in res]))
        eta = float(np.mean([m.eta for m in res]))
        pen = float(np.max([m.max_penetration_mm for m in res]))
        print(f"{name:34s} {len(asset.hulls):5d} {hold:6.2f} {sim:6.3f} {eta:6.3f} {pen:7.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", type=Path, default=ROOT / "policies" / "default.onnx")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=2)
    args = ap.parse_args()
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"
    )
    torus = torus_20k()
    wall, cpu, n = decomposition(torus)
    print(
        f"decomposition, {len(torus.faces)}-face torus: {wall:.2f} s wall, "
        f"{cpu:.2f} s CPU (one thread), {n} hulls"
    )
    # The repeat as another format: the STL's own (float32) coordinates written as OBJ, in
    # millimetres as CAD files are (docs/DESIGN.md "Meshes": ids agree where coordinates do).
    mm = torus.copy()
    mm.apply_scale(1000.0)
    stl = mm.export(file_type="stl")
    obj = trimesh.load(trimesh.util.wrap_as_stream(stl), file_type="stl").export(file_type="obj").encode()
    for name, secs in repeat_uploads(args.policy.parent, stl, obj, args.repeats).items():
        print(f"{name}: {secs:.2f}")
    policy_on_meshes(OnnxPolicy(args.policy), args.episodes)


if __name__ == "__main__":
    main()
