"""Drawn meshes of the objects and the table, with normals that match their shapes: hard
edges get a vertex per face (a box has 24 vertices, a cylinder flat caps), curved surfaces
share vertices with the surface's own normal. Each returns vertices float [v, 3] m (the
geom's frame: a MuJoCo cylinder's axis is its Z), normals [v, 3] and faces int [t, 3], wound
counter-clockwise seen from outside."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .objects import ObjectSpec

CYLINDER_SECTIONS = 48
SPHERE_SUBDIVISIONS = 3

Mesh = tuple[np.ndarray, np.ndarray, np.ndarray]


def box(half: np.ndarray) -> Mesh:
    """Six faces of four vertices each, every face with its own normal."""
    verts: list[np.ndarray] = []
    norms: list[np.ndarray] = []
    faces: list[list[int]] = []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            # Corners counter-clockwise around n: u x v = n for sign +1, swap for -1.
            square = (
                [(-1, -1), (1, -1), (1, 1), (-1, 1)] if sign > 0 else [(-1, -1), (-1, 1), (1, 1), (1, -1)]
            )
            base = len(verts)
            for a, b in square:
                p = np.zeros(3)
                p[axis], p[u], p[v] = sign * half[axis], a * half[u], b * half[v]
                verts.append(p)
                norms.append(n)
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return np.array(verts), np.array(norms), np.array(faces)


def cylinder(radius: float, half_length: float, sections: int = CYLINDER_SECTIONS) -> Mesh:
    """A smooth side (radial normals) and two flat caps (their own vertices, normal +-Z)."""
    ang = 2 * np.pi * np.arange(sections) / sections
    ring = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(sections)])
    k = np.arange(sections)
    k1 = (k + 1) % sections
    bottom = ring * radius - [0.0, 0.0, half_length]
    top = ring * radius + [0.0, 0.0, half_length]
    verts = [bottom, top]
    norms = [ring, ring]
    faces = [np.column_stack([k, k1, sections + k1]), np.column_stack([k, sections + k1, sections + k])]
    for sign in (1.0, -1.0):
        base = sum(len(v) for v in verts)
        centre = np.array([[0.0, 0.0, sign * half_length]])
        verts.append(np.vstack([centre, ring * radius + centre]))
        norms.append(np.tile([0.0, 0.0, sign], (sections + 1, 1)))
        fan = (
            np.column_stack([np.zeros(sections, int), 1 + k, 1 + k1])
            if sign > 0
            else np.column_stack([np.zeros(sections, int), 1 + k1, 1 + k])
        )
        faces.append(fan + base)
    return np.vstack(verts), np.vstack(norms), np.vstack(faces)


def sphere(radius: float) -> Mesh:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=radius)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    return verts, verts / np.linalg.norm(verts, axis=1, keepdims=True), np.asarray(mesh.faces)


def capsule(radius: float, half_length: float) -> Mesh:
    """A smooth capsule along Z, its cylinder ``half_length`` either side of the centre:
    each vertex's normal points away from the nearest point of the axis segment."""
    import trimesh

    mesh = trimesh.creation.capsule(height=2 * half_length, radius=radius, count=[CYLINDER_SECTIONS] * 2)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    axis = np.zeros_like(verts)
    axis[:, 2] = np.clip(verts[:, 2], -half_length, half_length)
    out = verts - axis
    return verts, out / np.linalg.norm(out, axis=1, keepdims=True), np.asarray(mesh.faces)


def ellipsoid(half: np.ndarray) -> Mesh:
    """A smooth ellipsoid of semi-axes ``half``: a scaled sphere, normals p / half^2."""
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0)
    verts = np.asarray(mesh.vertices, dtype=np.float64) * np.asarray(half[:3])
    grad = verts / np.square(np.asarray(half[:3]))
    return verts, grad / np.linalg.norm(grad, axis=1, keepdims=True), np.asarray(mesh.faces)


def of_mesh(obj: ObjectSpec) -> Mesh:
    """The drawn mesh of an uploaded mesh object: its canonical surface scaled, in the body's
    frame, normals area-weighted per vertex. Drawn unreflected: a left hand's trajectory is
    mirrored back onto the user's own object (mirror.py)."""
    import trimesh

    asset = obj.asset
    verts = np.asarray(asset.vertices, dtype=np.float64) * float(obj.scale or 1.0)
    faces = np.asarray(asset.faces, dtype=np.int64)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    return verts, np.asarray(mesh.vertex_normals, dtype=np.float64), faces


def of_geom(geom_type: int, size: np.ndarray) -> Mesh:
    """The drawn mesh of a MuJoCo primitive in its own frame, from its geom type and size
    (half extents; radius; radius and half length along Z)."""
    import mujoco

    g = mujoco.mjtGeom
    if geom_type == g.mjGEOM_SPHERE:
        return sphere(float(size[0]))
    if geom_type == g.mjGEOM_BOX:
        return box(np.asarray(size[:3]))
    if geom_type == g.mjGEOM_CYLINDER:
        return cylinder(float(size[0]), float(size[1]))
    if geom_type == g.mjGEOM_CAPSULE:
        return capsule(float(size[0]), float(size[1]))
    if geom_type == g.mjGEOM_ELLIPSOID:
        return ellipsoid(np.asarray(size[:3]))
    raise ValueError(f"no drawn mesh for MuJoCo geom type {geom_type}")
