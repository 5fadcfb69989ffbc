"""Uploaded meshes (docs/DESIGN.md "Meshes"): read a GLB, OBJ or STL body, canonicalise it,
check it, decompose it into convex hulls for the physics, and name it by a digest.

- ``load(data, media_type, size=, up=)`` -> ``MeshAsset``: the canonical mesh (Z up, metres,
  centred on its bounding box, the longest extent ``size``), its hulls (``decompose.py``)
  and its id.
- ``REGISTRY``: the assets this process holds, by id, and the sources (the server's store)
  that load one it does not; ``ObjectSpec(shape="mesh", mesh=id)`` resolves through it.

Every refusal is an ``InvalidMeshError`` whose message says what is wrong and what was
expected; nothing here writes anywhere.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import threading
import warnings
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .decompose import COACD_PARAMS, decompose
from .errors import InvalidMeshError, UnknownMeshError

# The media types of an upload and the format each names (docs/API.md "Objects: meshes").
MEDIA_TYPES: dict[str, str] = {"model/gltf-binary": "glb", "model/obj": "obj", "model/stl": "stl"}
# The file's own up axis when the upload does not say: glTF is Y up by its specification,
# OBJ by convention (Blender's and Maya's exporters), STL is Z up (CAD and 3D printing).
DEFAULT_UP: dict[str, str] = {"glb": "y", "obj": "y", "stl": "z"}
UP_AXES = ("y", "z")
ID_PATTERN = r"^[0-9a-f]{32}$"
_ID = re.compile(ID_PATTERN)
# Canonical vertices lie on a 1 micrometre grid: far below anything the physics resolves,
# far above the float32 noise of a format's round trip (7 digits of a 25 cm extent).
QUANTUM_M = 1e-6
# A hull this close to the mesh's volume is the mesh: one convex geom, no decomposition.
CONVEX_VOLUME_RATIO = 0.98
# The canonical form's version: part of every id, so that a change of canonicalisation or
# of the decomposition's parameters never reuses an id for different hulls.
CANON_VERSION = 1


@dataclass(frozen=True)
class MeshLimits:
    """The bounds of one upload (the server's settings carry them)."""

    max_bytes: int = 16 << 20
    max_faces: int = 50_000  # more are decimated to this many (quadric decimation)
    decompose_s: float = 30.0  # wall clock: twice the one-core target, for a loaded replica
    max_hulls: int = 16


@dataclass(frozen=True, eq=False)
class MeshAsset:
    """A canonical mesh and its collision hulls, in metres, Z up, centred on its bounding box.

    vertices: float [v, 3] m, the user's own surface (drawn in the GLB). faces: int32 [f, 3],
    counter-clockwise seen from outside where the mesh is closed. hulls: each float [k, 3] m,
    the vertices of one convex piece (MuJoCo takes their convex hull). extents: full extents
    x, y, z, m. ``convex``: one hull, the mesh's own; else CoACD's pieces.
    """

    id: str
    vertices: np.ndarray
    faces: np.ndarray
    hulls: tuple[np.ndarray, ...]
    extents: tuple[float, float, float]
    watertight: bool
    volume: float
    convex: bool
    source: dict[str, Any] = field(default_factory=dict)

    def info(self) -> dict[str, Any]:
        """The wire's ``ObjectInfo`` (docs/API.md), counts and not arrays."""
        return {
            "id": self.id,
            "extents": [round(float(e), 6) for e in self.extents],
            "vertices": len(self.vertices),
            "faces": len(self.faces),
            "hulls": len(self.hulls),
            "watertight": self.watertight,
            "convex": self.convex,
            "volume": float(f"{self.volume:.6g}"),
            "format": self.source.get("format"),
            "up": self.source.get("up"),
            "size": self.source.get("size"),
            "decimated_from": self.source.get("decimated_from"),
        }

    def to_bytes(self) -> bytes:
        """The stored form: an uncompressed .npz, no pickles (``from_bytes`` reads it)."""
        meta = {
            "id": self.id,
            "extents": list(self.extents),
            "watertight": self.watertight,
            "volume": self.volume,
            "convex": self.convex,
            "source": self.source,
            "version": CANON_VERSION,
        }
        arrays: dict[str, np.ndarray] = {
            "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            "vertices": self.vertices,
            "faces": self.faces,
        }
        arrays.update({f"hull{k}": h for k, h in enumerate(self.hulls)})
        out = io.BytesIO()
        np.savez(out, **arrays)  # type: ignore[arg-type]
        return out.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> MeshAsset:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            n = sum(1 for k in z.files if k.startswith("hull"))
            return cls(
                id=meta["id"],
                vertices=z["vertices"],
                faces=z["faces"],
                hulls=tuple(z[f"hull{k}"] for k in range(n)),
                extents=tuple(meta["extents"]),
                watertight=bool(meta["watertight"]),
                volume=float(meta["volume"]),
                convex=bool(meta["convex"]),
                source=meta["source"],
            )

    @property
    def nbytes(self) -> int:
        return int(self.vertices.nbytes + self.faces.nbytes + sum(h.nbytes for h in self.hulls))


# -- reading ----------------------------------------------------------------------------------


def format_of(media_type: str | None) -> str:
    """'glb', 'obj' or 'stl' for a Content-Type (parameters ignored); InvalidMeshError else."""
    kind = (media_type or "").split(";")[0].strip().lower()
    if kind not in MEDIA_TYPES:
        raise InvalidMeshError(f"expected Content-Type one of {sorted(MEDIA_TYPES)}, got {kind or 'none'!r}")
    return MEDIA_TYPES[kind]


def check_parameters(size: float | None, up: str | None, fmt: str) -> tuple[float | None, str]:
    """``size`` (the longest extent after scaling, m) and ``up`` checked; the up axis."""
    from .objects import EXTENT_MAX_M, EXTENT_MIN_M

    if size is not None and not (
        isinstance(size, int | float) and math.isfinite(size) and EXTENT_MIN_M <= size <= EXTENT_MAX_M
    ):
        raise InvalidMeshError(f"size must be a number in [{EXTENT_MIN_M}, {EXTENT_MAX_M}] m, got {size!r}")
    axis = DEFAULT_UP[fmt] if up is None else up
    if axis not in UP_AXES:
        raise InvalidMeshError(f"up must be one of {list(UP_AXES)}, got {up!r}")
    return (None if size is None else float(size)), axis


def _read(data: bytes, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    """Raw vertices float [v, 3] and faces int [f, 3] of the body, in the file's own frame
    (a glTF's node transforms applied)."""
    import trimesh

    if not data:
        raise InvalidMeshError(f"the body is empty; expected a {fmt.upper()} file")
    if fmt == "stl":
        _check_stl(data)
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            # (A file's NaN or infinite vertices warn in trimesh; _check_raw refuses them.)
            warnings.simplefilter("ignore", RuntimeWarning)
            scene = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force="scene")
            mesh = _one_mesh(scene, fmt)
    except InvalidMeshError:
        raise
    except IndexError as exc:
        raise InvalidMeshError(f"the {fmt.upper()}'s faces index past its vertex list ({exc})") from exc
    except Exception as exc:  # trimesh's readers raise anything on a malformed file
        raise InvalidMeshError(f"could not read the body as {fmt.upper()}: {exc}") from exc
    v = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    return v, f


def _one_mesh(scene: Any, fmt: str) -> Any:
    """The scene's triangle meshes as one, each in its node's place."""
    import trimesh

    found = [g for g in scene.geometry.values() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not found:
        what = "glTF holds no triangle mesh" if fmt == "glb" else f"{fmt.upper()} holds no triangles"
        raise InvalidMeshError(f"the {what}; expected at least one closed surface")
    return scene.to_mesh() if len(scene.geometry) > 1 or fmt == "glb" else found[0]


def _check_stl(data: bytes) -> None:
    """A binary STL says its triangle count; a body of another length is truncated (or not
    an STL), which trimesh would read as an empty file."""
    if data[:5].lower() == b"solid" and b"facet" in data[:1024]:
        return  # ASCII STL
    if len(data) < 84:
        raise InvalidMeshError(f"a binary STL has an 84-byte header; the body has {len(data)} bytes")
    n = int.from_bytes(data[80:84], "little")
    if len(data) != 84 + 50 * n:
        raise InvalidMeshError(
            f"truncated or not an STL: its header says {n} triangles (84 + 50 * {n} = "
            f"{84 + 50 * n} bytes), the body has {len(data)} bytes"
        )


def _check_raw(v: np.ndarray, f: np.ndarray) -> None:
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise InvalidMeshError(f"{bad} of {len(v)} vertices are NaN or infinite; expected finite coordinates")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise InvalidMeshError(
            f"faces index vertex {int(f.max())} of a list of {len(v)}; expected indices below {len(v)}"
        )


# -- canonical form ---------------------------------------------------------------------------

_UP_TO_Z = {"z": np.eye(3), "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])}


def _place(v: np.ndarray, up: str, size: float | None) -> np.ndarray:
    """Z up (a Y-up file turns +90 degrees about X: y -> z, z -> -y), scaled so that the
    longest extent is ``size`` (m), centred on the bounding box."""
    p = v @ _UP_TO_Z[up].T
    lo, hi = p.min(axis=0), p.max(axis=0)
    longest = float((hi - lo).max())
    if not longest > 0.0:
        raise InvalidMeshError("every vertex is the same point; expected a surface with volume")
    k = 1.0 if size is None else size / longest
    return (p - (lo + hi) / 2.0) * k


def _canonical(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quantised vertices int64 [v, 3] (units of QUANTUM_M) in sorted order, merged; faces
    int [f, 3] without degenerate or duplicate ones, each starting at its lowest index (the
    winding kept), sorted. The same surface gives the same arrays whatever the file's order."""
    q = np.round(v / QUANTUM_M).astype(np.int64)
    uq, inverse = np.unique(q, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[f]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[keep]
    # A zero-area face of three distinct points (collinear) is degenerate too.
    p = uq[faces].astype(np.float64)
    area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    faces = faces[area2 > 0.0]
    faces = _rotate_lowest_first(faces)
    faces = np.unique(faces, axis=0)  # duplicates, and sorted
    # Duplicates up to winding (a face and its reverse): keep the first of the sorted order.
    key = np.sort(faces, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    faces = faces[np.sort(first)]
    used = np.unique(faces)
    remap = np.full(len(uq), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return uq[used], remap[faces]


def _rotate_lowest_first(faces: np.ndarray) -> np.ndarray:
    k = np.argmin(faces, axis=1)
    idx = (k[:, None] + np.arange(3)[None, :]) % 3
    return np.take_along_axis(faces, idx, axis=1)


def _orient(q: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, bool, float]:
    """Consistent winding with outward normals (trimesh's repair), then the canonical face
    order again; whether the surface is closed, and its volume (m^3; its hull's if open)."""
    import trimesh

    mesh = trimesh.Trimesh(q * QUANTUM_M, f, process=False)
    trimesh.repair.fix_normals(mesh, multibody=True)  # type: ignore[no-untyped-call]
    faces = np.unique(_rotate_lowest_first(np.asarray(mesh.faces, dtype=np.int64)), axis=0)
    mesh = trimesh.Trimesh(q * QUANTUM_M, faces, process=False)
    watertight = bool(mesh.is_watertight)
    volume = float(abs(mesh.volume)) if watertight else 0.0
    return faces, watertight, volume


def _check_solid(points: np.ndarray) -> None:
    """Points that span three dimensions (their centred singular values), before any hull."""
    if len(points) >= 4:
        sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
        if sv[2] > 1e-9 * sv[0]:
            return
    raise InvalidMeshError(f"the mesh has no volume: its {len(points)} points lie in one plane or line")


def _hull(points: np.ndarray) -> Any:
    import trimesh

    try:
        hull = trimesh.convex.convex_hull(points)
    except Exception as exc:  # qhull: coplanar or collinear points
        raise InvalidMeshError(
            f"the mesh has no volume: its {len(points)} points lie in one plane or line (qhull: "
            f"{str(exc).split(chr(10))[0][:80]})"
        ) from exc
    if not hull.volume > 0.0:
        raise InvalidMeshError("the mesh is flat: its convex hull has no volume")
    return hull


def mesh_id(q: np.ndarray, faces: np.ndarray, params: dict[str, Any]) -> str:
    """sha256 of the canonical arrays (little-endian int64 vertices in micrometres, int32
    faces) and the processing parameters, as 32 hex digits: the same on every replica."""
    h = hashlib.sha256()
    h.update(json.dumps({"version": CANON_VERSION, **params}, sort_keys=True).encode())
    h.update(np.ascontiguousarray(q, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(faces, dtype="<i4").tobytes())
    return h.hexdigest()[:32]


def _check_extents(extents: np.ndarray) -> None:
    from .objects import EXTENT_MAX_M, EXTENT_MIN_M

    if (extents < EXTENT_MIN_M).any() or (extents > EXTENT_MAX_M).any():
        got = ", ".join(f"{e:.4g}" for e in extents)
        raise InvalidMeshError(
            f"extents ({got}) m after scaling: each must be within [{EXTENT_MIN_M}, {EXTENT_MAX_M}] m "
            "(a hand-sized object); give size= the longest extent in metres"
        )


def valid_id(mesh_id: object) -> bool:
    return isinstance(mesh_id, str) and _ID.match(mesh_id) is not None


def load(
    data: bytes,
    media_type: str,
    size: float | None = None,
    up: str | None = None,
    limits: MeshLimits | None = None,
    known: Callable[[str], MeshAsset | None] | None = None,
) -> MeshAsset:
    """The canonical ``MeshAsset`` of an uploaded file; InvalidMeshError for any bad upload.
    ``known``: the asset of an id already held (its hulls are then not computed again)."""
    limits = limits or MeshLimits()
    fmt = format_of(media_type)
    size, axis = check_parameters(size, up, fmt)
    if len(data) > limits.max_bytes:
        raise InvalidMeshError(f"the body has {len(data)} bytes, at most {limits.max_bytes} are taken")
    v, f = _read(data, fmt)
    _check_raw(v, f)
    placed = _place(v, axis, size)
    decimated_from = None
    if len(f) > limits.max_faces:
        decimated_from = len(f)
        placed, f = _decimate(placed, f, limits.max_faces)
    q, faces = _canonical(placed, f)
    if not len(faces):
        raise InvalidMeshError("no face is left after removing degenerate ones; expected a surface")
    points = q * QUANTUM_M
    extents = np.round(points.max(axis=0) - points.min(axis=0), 9)  # (whole micrometres)
    _check_solid(points)
    _check_extents(extents)
    try:
        faces, watertight, volume = _orient(q, faces)
    except Exception as exc:  # trimesh's repair on a surface it cannot orient
        raise InvalidMeshError(f"could not orient the mesh's faces: {str(exc)[:160]}") from exc
    params = {"max_hulls": limits.max_hulls, "coacd": COACD_PARAMS}
    ident = mesh_id(q, faces, params)
    held = known(ident) if known is not None else None
    if held is not None:
        return held
    hull = _hull(points)
    convex = watertight and volume >= CONVEX_VOLUME_RATIO * float(hull.volume)
    if convex:
        hulls: tuple[np.ndarray, ...] = (np.asarray(hull.vertices, dtype=np.float64),)
    else:
        hulls = decompose(points, faces, limits)
    return MeshAsset(
        id=ident,
        vertices=points,
        faces=faces.astype(np.int32),
        hulls=hulls,
        extents=(float(extents[0]), float(extents[1]), float(extents[2])),
        watertight=watertight,
        volume=volume if watertight else float(hull.volume),
        convex=convex,
        source={"format": fmt, "up": axis, "size": size, "decimated_from": decimated_from},
    )


def _decimate(v: np.ndarray, f: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The mesh decimated to ``count`` faces (quadric error, fast-simplification through
    trimesh: deterministic); refused where that cannot be done."""
    import trimesh

    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            out = trimesh.Trimesh(v, f, process=False).simplify_quadric_decimation(face_count=count)
    except Exception as exc:
        raise InvalidMeshError(
            f"the mesh has {len(f)} faces, more than the {count} taken, and could not be decimated "
            f"({str(exc)[:120]}); decimate it first"
        ) from exc
    faces = np.asarray(out.faces, dtype=np.int64)
    if not 0 < len(faces) <= count:
        raise InvalidMeshError(f"the mesh has {len(f)} faces, at most {count} are taken; decimate it first")
    return np.asarray(out.vertices, dtype=np.float64), faces


# -- the registry -----------------------------------------------------------------------------

Source = Callable[[str], "MeshAsset | None"]


class MeshRegistry:
    """The assets this process holds by id (an LRU of ``max_items``), and the sources that
    can load one it does not (the server's store). Thread-safe."""

    def __init__(self, max_items: int = 64) -> None:
        self.max_items = max_items
        self._assets: OrderedDict[str, MeshAsset] = OrderedDict()
        self._sources: list[Source] = []
        self._lock = threading.Lock()

    def put(self, asset: MeshAsset) -> None:
        with self._lock:
            self._assets[asset.id] = asset
            self._assets.move_to_end(asset.id)
            while len(self._assets) > self.max_items:
                self._assets.popitem(last=False)

    def add_source(self, source: Source) -> None:
        with self._lock:
            self._sources.append(source)

    def remove_source(self, source: Source) -> None:
        with self._lock:
            if source in self._sources:
                self._sources.remove(source)

    def get(self, mesh_id: str) -> MeshAsset:
        """The asset of ``mesh_id``; UnknownMeshError if no source holds it."""
        if not valid_id(mesh_id):
            raise InvalidMeshError(f"mesh must be an id of 32 lowercase hex digits, got {mesh_id!r}")
        with self._lock:
            found = self._assets.get(mesh_id)
            if found is not None:
                self._assets.move_to_end(mesh_id)
                return found
            sources = list(self._sources)
        for source in sources:
            asset = source(mesh_id)
            if asset is not None:
                self.put(asset)
                return asset
        raise UnknownMeshError(f"mesh {mesh_id!r} is not held here; upload it with POST /objects")


REGISTRY = MeshRegistry()


def resolve(mesh_id: str) -> MeshAsset:
    """The asset of an id, from the process's registry."""
    return REGISTRY.get(mesh_id)
