"""The convex decomposition of a non-convex uploaded mesh (docs/DESIGN.md "Meshes"): CoACD
in a child process on one thread, so that its time bound can stop it and a crash in it is a
refused upload. ``python -m mimicgrasp.core.decompose`` is that child: the mesh as .npz on
stdin, the hulls as .npz on stdout.
"""

from __future__ import annotations

import io
import os
import subprocess  # decompose runs this package's own module  # nosec B404
import sys
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import InvalidMeshError

if TYPE_CHECKING:
    from .meshes import MeshLimits

# CoACD's parameters (github.com/SarahWeiii/CoACD, its README "Parameters"), chosen for time:
# every mesh is first remeshed as a manifold on a 20-voxel grid (its defaults: only when not
# manifold, 50 voxels), so the cost no longer grows with the upload's faces; a concavity
# threshold of 0.2 (default 0.05: a hand needs no finer pieces), 300 samples per part and a
# short tree search (10 nodes, 20 iterations, depth 2; defaults 20, 150, 3). A 20k-face torus
# takes about 4 s of one core (bench/meshes.py; the defaults took over 40 s for an 864-face
# mug). Hulls are decimated to 64 vertices: plenty for a fingertip, cheap for MuJoCo.
COACD_PARAMS: dict[str, Any] = {
    "threshold": 0.2,
    "preprocess_mode": "on",
    "preprocess_resolution": 20,
    "resolution": 300,
    "mcts_nodes": 10,
    "mcts_iterations": 20,
    "mcts_max_depth": 2,
    "merge": True,
    "decimate": True,
    "max_ch_vertex": 64,
    "seed": 0,
}


def decompose(vertices: np.ndarray, faces: np.ndarray, limits: MeshLimits) -> tuple[np.ndarray, ...]:
    """CoACD's convex pieces (at most ``limits.max_hulls``), each its vertices float [k, 3] m.

    It runs in a child process on one thread: the time bound can stop it (a C call in this
    process could not be), and a crash in it is a refused upload, not a lost server."""
    payload = io.BytesIO()
    np.savez(payload, vertices=vertices, faces=faces, max_hulls=np.array(limits.max_hulls))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    try:
        done = subprocess.run(  # fixed argv, data on stdin  # nosec B603
            [sys.executable, "-m", "mimicgrasp.core.decompose"],
            input=payload.getvalue(),
            capture_output=True,
            timeout=limits.decompose_s,
            env=env,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        raise InvalidMeshError(
            f"the convex decomposition took longer than {limits.decompose_s} s; "
            "upload a simpler mesh (fewer faces, fewer concave parts)"
        ) from exc
    if done.returncode != 0:
        why = done.stderr.decode(errors="replace").strip().splitlines()[-1:] or ["no message"]
        raise InvalidMeshError(f"the convex decomposition failed on this mesh: {why[0][:200]}")
    with np.load(io.BytesIO(done.stdout), allow_pickle=False) as z:
        hulls = tuple(z[f"hull{k}"] for k in range(len(z.files)))
    if not hulls:
        raise InvalidMeshError("the convex decomposition found no piece with volume")
    return hulls


def _decompose_here(vertices: np.ndarray, faces: np.ndarray, max_hulls: int) -> list[np.ndarray]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), max_convex_hull=max_hulls, **COACD_PARAMS)
    return [np.asarray(v, dtype=np.float64) for v, _ in parts if len(v) >= 4]


def _main() -> None:
    """The child process of ``decompose``: the mesh as .npz on stdin, the hulls on stdout."""
    with np.load(io.BytesIO(sys.stdin.buffer.read()), allow_pickle=False) as z:
        hulls = _decompose_here(z["vertices"], z["faces"], int(z["max_hulls"]))
    out = io.BytesIO()
    np.savez(out, **{f"hull{k}": h for k, h in enumerate(hulls)})  # type: ignore[arg-type]
    sys.stdout.buffer.write(out.getvalue())


if __name__ == "__main__":
    _main()
