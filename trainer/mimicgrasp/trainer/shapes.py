"""Procedural objects for training on geometry, not on names (docs/TRAINING.md "Objects"):
random convex shapes (hulls of random point sets, superquadrics) and non-convex compounds
(unions of two to four primitives), each a ``MeshAsset`` registered in this process, so that
``ObjectSpec(shape="mesh", mesh=id)`` builds it as it builds an uploaded mesh.

Every draw is a pure function of the generator's state; the id is a digest of the asset's
arrays (meshes.mesh_id), so the same draw gives the same id and the same compiled scene.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from mimicgrasp.core.meshes import QUANTUM_M, REGISTRY, MeshAsset, mesh_id
from mimicgrasp.core.objects import EXTENT_MAX_M, EXTENT_MIN_M

KINDS = ("hull", "superquadric", "compound")
# Superquadric exponents (Barr 1981): 2/e in [0.2, 2] spans boxes (small e) to diamonds;
# e <= 2 keeps the solid convex, so one hull is exact.
SUPERQUADRIC_E = (0.2, 2.0)
SUPERQUADRIC_GRID = 16  # samples per angle: 16 x 16 points, a few hundred faces
HULL_POINTS = (8, 40)  # points of a random hull


def _extents(rng: np.random.Generator, extent_range: tuple[float, float]) -> np.ndarray:
    lo, hi = np.log(extent_range)
    return np.exp(rng.uniform(lo, hi, 3))


def _random_hull(rng: np.random.Generator, extents: np.ndarray) -> trimesh.Trimesh:
    """The convex hull of random points in an ellipsoid of these full extents."""
    n = int(rng.integers(HULL_POINTS[0], HULL_POINTS[1] + 1))
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = rng.uniform(0.6, 1.0, (n, 1)) ** (1 / 3)
    return trimesh.convex.convex_hull(direction * radius * extents / 2)


def _superquadric(rng: np.random.Generator, extents: np.ndarray) -> trimesh.Trimesh:
    """A superellipsoid of these full extents, exponents drawn in SUPERQUADRIC_E."""
    e1, e2 = rng.uniform(*SUPERQUADRIC_E, 2)
    eta = np.linspace(-math.pi / 2, math.pi / 2, SUPERQUADRIC_GRID)
    omega = np.linspace(-math.pi, math.pi, 2 * SUPERQUADRIC_GRID, endpoint=False)
    eta, omega = np.meshgrid(eta, omega)

    def f(w: np.ndarray, m: float) -> np.ndarray:
        return np.sign(w) * np.abs(w) ** m

    pts = np.stack(
        [
            f(np.cos(eta), e1) * f(np.cos(omega), e2),
            f(np.cos(eta), e1) * f(np.sin(omega), e2),
            f(np.sin(eta), e1),
        ],
        axis=-1,
    ).reshape(-1, 3)
    return trimesh.convex.convex_hull(pts * extents / 2)


def _primitive(rng: np.random.Generator, extents: np.ndarray) -> trimesh.Trimesh:
    kind = int(rng.integers(3))
    if kind == 0:
        return trimesh.creation.box(extents=extents)
    if kind == 1:
        return trimesh.creation.cylinder(
            radius=float(extents[:2].min()) / 2, height=float(extents[2]), sections=24
        )
    return trimesh.creation.icosphere(subdivisions=2, radius=0.5).apply_scale(extents)


def _compound(
    rng: np.random.Generator, extent_range: tuple[float, float]
) -> tuple[list[trimesh.Trimesh], list[np.ndarray]]:
    """Two to four primitives, each placed touching or overlapping the first, turned at random
    about the vertical: a non-convex object (a mallet, a cross, a toy)."""
    parts: list[trimesh.Trimesh] = []
    lo, hi = extent_range
    for k in range(int(rng.integers(2, 5))):
        part = _primitive(rng, _extents(rng, (lo, hi * 0.7)))
        if k:
            angle = rng.uniform(0.0, 2 * math.pi)
            axis = rng.normal(size=3)
            part.apply_transform(trimesh.transformations.rotation_matrix(angle, axis / np.linalg.norm(axis)))
            # Its centre within the first part's box, so the pieces form one body.
            half = parts[0].extents / 2
            part.apply_translation(rng.uniform(-half, half))
        parts.append(part)
    return parts, [np.asarray(p.convex_hull.vertices, dtype=np.float64) for p in parts]


def draw(rng: np.random.Generator, kind: str, extent_range: tuple[float, float]) -> MeshAsset:
    """A procedural object of ``kind`` (KINDS), registered in meshes.REGISTRY, its longest
    extent within ``extent_range`` and every extent within the object limits."""
    mesh: trimesh.Trimesh
    if kind == "compound":
        parts, hulls = _compound(rng, extent_range)
        mesh = trimesh.Trimesh(
            vertices=np.concatenate([p.vertices for p in parts]),
            faces=np.concatenate(
                [p.faces + sum(len(q.vertices) for q in parts[:k]) for k, p in enumerate(parts)]
            ),
            process=False,
        )
    else:
        make = _random_hull if kind == "hull" else _superquadric
        mesh = make(rng, _extents(rng, extent_range))
        hulls = [np.asarray(mesh.vertices, dtype=np.float64)]
    centre = (mesh.bounds[0] + mesh.bounds[1]) / 2
    extents = mesh.extents
    # Scaled into the limits: the longest extent at most the range's top, none below the floor.
    scale = min(1.0, extent_range[1] / float(extents.max()))
    scale = max(scale, EXTENT_MIN_M * 1.001 / float(extents.min()))
    scale = min(scale, EXTENT_MAX_M / float(extents.max()))
    q: np.ndarray = np.round((np.asarray(mesh.vertices) - centre) * scale / QUANTUM_M).astype(np.int64)
    faces = np.asarray(mesh.faces, dtype=np.int32)
    hulls_m = tuple(np.round((h - centre) * scale / QUANTUM_M) * QUANTUM_M for h in hulls)
    points: np.ndarray = q * QUANTUM_M
    ext = points.max(axis=0) - points.min(axis=0)
    asset = MeshAsset(
        id=mesh_id(q, faces, {"procedural": kind, "hulls": len(hulls_m)}),
        vertices=points,
        faces=faces,
        hulls=hulls_m,
        extents=(float(ext[0]), float(ext[1]), float(ext[2])),
        watertight=bool(mesh.is_watertight),
        volume=float(sum(trimesh.convex.convex_hull(h).volume for h in hulls_m)),
        convex=len(hulls_m) == 1,
        source={"format": "procedural", "kind": kind},
    )
    REGISTRY.put(asset)
    return asset
