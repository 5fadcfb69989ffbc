"""``mimicgrasp``: the SDK on the command line.

mimicgrasp grasp sphere --scale 0.75 -o grasp.glb      (format from the suffix)
mimicgrasp grasp box --size 0.05 0.05 0.12 --orientation 0 0 0 1 -o box.glb
mimicgrasp grasp mug.obj --size 0.1 -o mug.glb          (a mesh file: uploaded first)
mimicgrasp upload mug.stl --size 0.1 --up z             (prints the ObjectInfo JSON)
mimicgrasp batch objects.csv -o out/ --format glb       (CSV with a header row: BATCH_COLUMNS)
mimicgrasp policies
mimicgrasp health
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import struct
import sys
from pathlib import Path
from typing import Any

from mimicgrasp.wire import APPROACHES, ATTEMPTS_DEFAULT, MESH_ID_PATTERN, GraspRequest

from ._base import MESH_TYPES, MESH_UP, Upload, is_mesh_path, upload_of
from ._sync import GraspClient
from .errors import MimicGraspClientError


def _finger_scale(text: str) -> Any:
    text = text.strip()
    return json.loads(text) if text.startswith("[") else float(text)


def _metrics_of_glb(data: bytes) -> dict[str, Any]:
    (jlen,) = struct.unpack_from("<I", data, 12)
    doc = json.loads(data[20 : 20 + jlen])
    metrics: dict[str, Any] = doc.get("extras", {}).get("metrics", {})
    return metrics


def _numbers(text: str) -> list[float]:
    """A CSV cell of several numbers: ``0.05 0.05 0.12``, ``0.05,0.05,0.12`` or a JSON list."""
    text = text.strip()
    if text.startswith("["):
        value = json.loads(text)
        if not isinstance(value, list):
            raise ValueError(text)
        return [float(v) for v in value]
    return [float(v) for v in text.replace(",", " ").split()]


def _grasp_object(a: argparse.Namespace) -> tuple[str | None, dict[str, Any]]:
    """The positional object: a shape's name, a mesh file (uploaded first, ``--size`` its
    longest extent) or an uploaded mesh's id; -> (shape or path, the object's keywords)."""
    size = a.size
    if re.match(MESH_ID_PATTERN, a.object):
        if size is not None or a.up is not None:
            raise _Usage(f"--size and --up belong to an upload; {a.object!r} names an uploaded mesh")
        return None, {"mesh": a.object}
    if is_mesh_path(a.object):
        if size is not None and len(size) != 1:
            raise _Usage(f"--size of a mesh: one number (its longest extent, metres), got {size}")
        return a.object, {"size": None if size is None else size[0], "up": a.up}
    if a.up is not None:
        raise _Usage(f"--up belongs to a mesh file, not to the shape {a.object!r}")
    if size is not None and len(size) != 3:
        raise _Usage(f"--size of a {a.object!r}: three numbers (full extents x y z, metres), got {size}")
    return a.object, {"size": size}


class _Usage(ValueError):
    """A command-line mistake (exit status 2)."""


def cmd_grasp(c: GraspClient, a: argparse.Namespace) -> int:
    try:
        shape, form = _grasp_object(a)
    except _Usage as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    kw = {
        **form,
        "radius": a.radius,
        "height": a.height,
        "orientation": a.orientation,
        "position": tuple(a.position),
        "yaw": a.yaw,
        "finger_scale": _finger_scale(a.finger_scale),
        "seed": a.seed,
        "policy": a.policy,
        "fps": a.fps,
        "skeleton": a.skeleton,
        "side": a.side,
        "root": a.root,
        "approach": a.approach,
        "candidates": a.candidates,
        "attempts": a.attempts,
    }
    out = Path(a.output)
    if out.suffix.lower() == ".glb":
        c.save_glb(out, shape, a.scale, **kw)
        metrics = _metrics_of_glb(out.read_bytes())
    elif out.suffix.lower() == ".json":
        res = c.grasp(shape, a.scale, **kw)
        out.write_text(res.response.model_dump_json())
        metrics = res.response.metrics.model_dump()
    else:
        print(f"error: output must end in .glb or .json, got {out.name!r}", file=sys.stderr)
        return 2
    print(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in metrics.items() if k != "fingertip_contacts"))
    return 0


def cmd_upload(c: GraspClient, a: argparse.Namespace) -> int:
    print(c.upload(a.file, size=a.size, up=a.up).model_dump_json())
    return 0


# The batch CSV's columns (a header row names them, in any order): shape or mesh is required;
# each row gives the paper's scale or the shape's size fields (docs/API.md "Objects"), or a
# mesh: an uploaded mesh's id or a mesh file's path relative to the CSV (uploaded first, with
# size its longest extent and up); size and orientation are several numbers in one cell
# ("0.05 0.05 0.12"); a column left empty in a row takes the request's default.
BATCH_COLUMNS = (
    "shape",
    "mesh",
    "up",
    "scale",
    "size",
    "radius",
    "height",
    "orientation",
    "finger_scale",
    "seed",
    "policy",
    "fps",
    "skeleton",
    "side",
    "root",
    "x",
    "y",
    "yaw",
    "name",
)
_OBJECT_COLUMNS = ("shape", "mesh")  # one of them
# A mesh file's row is checked with this id in its place until the file is uploaded.
_PLACEHOLDER_ID = "0" * 32
# Where each request field comes from (the field's dotted name in the server's problem).
_COLUMN_OF_FIELD = {
    "object.shape": "shape",
    "object.mesh": "mesh",
    "object.scale": "scale",
    "object.size": "size",
    "object.radius": "radius",
    "object.height": "height",
    "object.orientation": "orientation",
    "object.position": "x",
    "object.yaw": "yaw",
    "hand.finger_scale": "finger_scale",
    "hand.side": "side",
}


class BatchError(ValueError):
    """A CSV mistake, named by row (as a spreadsheet numbers them: the header is row 1) and
    column."""

    def __init__(self, path: Path, row: int, column: str | None, message: str) -> None:
        where = f"{path.name} row {row}" + (f", column {column}" if column else "")
        super().__init__(f"{where}: {message}")


def _cell(path: Path, row: int, column: str, text: str, parse: Any) -> Any:
    try:
        return parse(text)
    except (ValueError, json.JSONDecodeError):
        kinds = {float: "a number", int: "an integer", _numbers: "numbers separated by spaces"}
        kind = kinds.get(parse, "a number or a JSON list")
        raise BatchError(path, row, column, f"expected {kind}, got {text!r}") from None


Item = tuple[str, GraspRequest, Upload | None]  # output name, request, a mesh file to upload first


def _mesh_of_row(path: Path, row: int, cells: dict[str, str], size: Any) -> tuple[str | None, Upload | None]:
    """The mesh cell: an id as it is, or a file (relative to the CSV) to upload with size and up."""
    text = (cells.get("mesh") or "").strip()
    up = (cells.get("up") or "").strip() or None
    if not text or re.match(MESH_ID_PATTERN, text):
        if up is not None:
            raise BatchError(path, row, "up", f"up belongs to a mesh file, got {up!r} for mesh {text!r}")
        return text or None, None
    if size is not None and len(size) != 1:
        raise BatchError(path, row, "size", f"a mesh file takes one size (its longest extent, m), got {size}")
    file = Path(text) if Path(text).is_absolute() else path.parent / text
    try:
        return _PLACEHOLDER_ID, upload_of(file, None if size is None else size[0], up)
    except MimicGraspClientError as exc:
        raise BatchError(path, row, "up" if str(exc).startswith("up:") else "mesh", str(exc)) from None


def _request_of_row(path: Path, row: int, cells: dict[str, str]) -> tuple[GraspRequest, Upload | None]:
    def get(column: str, parse: Any, default: Any) -> Any:
        text = (cells.get(column) or "").strip()
        return _cell(path, row, column, text, parse) if text else default

    size = get("size", _numbers, None)
    mesh, upload = _mesh_of_row(path, row, cells, size)
    try:
        req = GraspClient.build_request(
            (cells.get("shape") or "").strip() or None,
            get("scale", float, None),
            mesh=mesh,
            size=None if upload else size,
            radius=get("radius", float, None),
            height=get("height", float, None),
            orientation=get("orientation", _numbers, None),
            position=(get("x", float, 0.0), get("y", float, 0.0)),
            yaw=get("yaw", float, 0.0),
            finger_scale=get("finger_scale", _finger_scale, 1.0),
            seed=get("seed", int, 0),
            policy=(cells.get("policy") or "").strip() or "default",
            fps=get("fps", int, 30),
            skeleton=(cells.get("skeleton") or "").strip() or "native",
            side=(cells.get("side") or "").strip() or "right",
            root=(cells.get("root") or "").strip() or "world",
        )
        return req, upload
    except MimicGraspClientError as exc:
        problem = getattr(exc, "problem", {})
        errors = problem.get("errors") or [{}]
        field = str(errors[0].get("field", ""))
        column = next((c for f, c in _COLUMN_OF_FIELD.items() if field.startswith(f)), field or None)
        raise BatchError(path, row, column, str(errors[0].get("message") or exc)) from None


def _read_batch(path: Path) -> list[Item]:
    """(output name, request, mesh file to upload first) for every data row of the CSV at
    ``path``: every mistake is found before the first request."""
    items = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = [c.strip() for c in reader.fieldnames or []]
        if not any(column in header for column in _OBJECT_COLUMNS):
            raise BatchError(path, 1, "shape", f"the header row has no 'shape' column (nor 'mesh'): {header}")
        for column in header:
            if column not in BATCH_COLUMNS:
                raise BatchError(path, 1, column, f"unknown column; the columns are {list(BATCH_COLUMNS)}")
        reader.fieldnames = header
        for k, cells in enumerate(reader, start=1):
            row = reader.line_num
            req, upload = _request_of_row(path, row, cells)
            label = _label(req) if upload is None else Path(str(cells.get("mesh")).strip()).stem
            name = (cells.get("name") or "").strip() or f"{k:04d}_{label}"
            items.append((name, req, upload))
    return items


def _label(req: GraspRequest) -> str:
    """``cube_0.7`` for the paper's form, ``box_0.05x0.05x0.12``, ``cylinder_r0.02_h0.18``,
    ``mesh_<first 8 hex digits of the id>``."""
    o = req.object
    if o.mesh is not None:
        return f"mesh_{o.mesh[:8]}"
    if o.scale is not None:
        return f"{o.shape}_{o.scale}"
    if o.size is not None:
        return f"{o.shape}_" + "x".join(f"{v:g}" for v in o.size)
    return f"{o.shape}_r{o.radius:g}" + ("" if o.height is None else f"_h{o.height:g}")


def cmd_batch(c: GraspClient, a: argparse.Namespace) -> int:
    try:
        items = _read_batch(Path(a.csv))
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.output)
    out.mkdir(parents=True, exist_ok=True)
    failed = 0
    rows = []
    for k, (name, req, upload) in enumerate(items, start=1):
        try:
            if upload is not None:  # the same unchanged file is sent once for all its rows
                req = c.with_mesh(req, c.upload_once(upload).id)
            text = _one_of_batch(c, req, out / f"{name}.{a.format}", a.format)
        except MimicGraspClientError as exc:
            failed += 1
            text = f"FAILED: {exc}"
        rows.append((name, text))
        bar = "#" * (30 * k // len(items))
        print(f"\r[{bar:<30}] {k}/{len(items)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    width = max((len(n) for n, _ in rows), default=4)
    for name, text in rows:
        print(f"{name:<{width}}  {text}")
    print(f"{len(items) - failed} succeeded, {failed} failed")
    return 1 if failed else 0


def _one_of_batch(c: GraspClient, req: GraspRequest, target: Path, fmt: str) -> str:
    """Write one grasp of a batch to ``target``; its metrics in one line."""
    if fmt == "glb":
        target.write_bytes(c.grasp_request_glb(req))
        m: dict[str, Any] = _metrics_of_glb(target.read_bytes())
    else:
        res = c.grasp_request(req)
        target.write_text(res.response.model_dump_json())
        m = res.metrics.model_dump()
    return (
        f"sim {m['sim']:.1%}  eta {m['eta']:.1%}  hold {'yes' if m['hold_success'] else 'no'}  "
        f"penetration {m['max_penetration_mm']:.1f} mm"
    )


def cmd_policies(c: GraspClient, a: argparse.Namespace) -> int:
    for p in c.policies().policies:
        setting = p.metadata.get("reward_setting", "?")
        print(f"{p.name}  version {p.version}  sha256 {p.sha256[:12]}  setting {setting}")
    return 0


def cmd_health(c: GraspClient, a: argparse.Namespace) -> int:
    print(json.dumps(c.health()))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="mimicgrasp", description="MimicGrasp: learned hand grasps, from the command line."
    )
    ap.add_argument("--url", help="server URL (default: $MIMICGRASP_URL or http://127.0.0.1:8000)")
    ap.add_argument("--api-key", help="API key (default: $MIMICGRASP_API_KEY)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("grasp", help="one grasp to a .glb or .json file")
    g.add_argument(
        "object",
        help="sphere, cube or cylinder with --scale; box, sphere, cylinder, capsule, ellipsoid with "
        f"their sizes; a mesh file ({', '.join(MESH_TYPES)}: uploaded first) or an uploaded mesh's id",
    )
    g.add_argument(
        "--scale", type=float, help="the paper's lambda (sphere, cube, cylinder); a mesh's multiplier"
    )
    g.add_argument(
        "--size",
        type=float,
        nargs="+",
        metavar="M",
        help="box, ellipsoid: full extents X Y Z, metres; a mesh file: its longest extent, metres",
    )
    g.add_argument(
        "--up", choices=MESH_UP, help="a mesh file's up axis (default: y for .glb/.obj, z for .stl)"
    )
    g.add_argument("--radius", type=float, help="sphere, cylinder, capsule: metres")
    g.add_argument("--height", type=float, help="cylinder, capsule: end-to-end length, metres")
    g.add_argument(
        "--orientation",
        type=float,
        nargs=4,
        metavar=("X", "Y", "Z", "W"),
        help="a unit quaternion, world frame (identity: a box's z, a cylinder's axis up)",
    )
    g.add_argument("--finger-scale", default="1.0", help="a number, or JSON: 5 numbers or 5 lists of 3")
    g.add_argument(
        "--position",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("X", "Y"),
        help="object centre on the table, metres",
    )
    g.add_argument("--yaw", type=float, default=0.0, help="object rotation about up, radians")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--policy", default="default")
    g.add_argument("--fps", type=int, default=30)
    g.add_argument(
        "--skeleton",
        default="native",
        choices=("native", "mixamo", "webxr", "vrm"),
        help="GLB bone names",
    )
    g.add_argument("--side", default="right", choices=("right", "left"), help="which hand")
    g.add_argument("--root", default="world", choices=("world", "wrist"), help="wrist: a hand-local clip")
    g.add_argument("--approach", default="auto", choices=APPROACHES, help="how the wrist reaches the object")
    g.add_argument(
        "--candidates", type=int, default=1, help="approaches to try, 1 to 8; the best is answered"
    )
    g.add_argument(
        "--attempts",
        type=int,
        default=ATTEMPTS_DEFAULT,
        help=f"rollouts in all while none holds, 1 to 8 (default {ATTEMPTS_DEFAULT}; 1: the best alone)",
    )
    g.add_argument("-o", "--output", required=True, help="output file, .glb or .json")
    u = sub.add_parser(
        "upload",
        help="upload a mesh (POST /objects); prints its id, extents, hulls as JSON",
        description=f"Upload a mesh file ({', '.join(MESH_TYPES)}); grasp it by the id it prints.",
    )
    u.add_argument("file", help=f"a mesh file: {', '.join(MESH_TYPES)}")
    u.add_argument(
        "--size", type=float, help="its longest extent after scaling, metres (default: file units)"
    )
    u.add_argument("--up", choices=MESH_UP, help="the file's up axis (default: y for .glb/.obj, z for .stl)")
    b = sub.add_parser(
        "batch",
        help="grasps for every row of a CSV",
        description="A header row names the columns: "
        + ", ".join(BATCH_COLUMNS)
        + " (shape, and scale or the shape's size, radius, height; or mesh: an uploaded mesh's id, or a"
        " mesh file's path relative to the CSV with size its longest extent and up; size and orientation:"
        " numbers separated by spaces in one cell; metres, radians; name: the output file's).",
    )
    b.add_argument("csv")
    b.add_argument("-o", "--output", required=True, help="output folder")
    b.add_argument("--format", choices=("json", "glb"), default="json", help="one <name>.json or .glb a row")
    sub.add_parser("policies", help="list the server's policies")
    sub.add_parser("health", help="the server's readiness")
    a = ap.parse_args(argv)
    commands = {
        "grasp": cmd_grasp,
        "upload": cmd_upload,
        "batch": cmd_batch,
        "policies": cmd_policies,
        "health": cmd_health,
    }
    try:
        with GraspClient(a.url, api_key=a.api_key) as c:
            return commands[a.cmd](c, a)
    except MimicGraspClientError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
