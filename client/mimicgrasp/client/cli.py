"""``mimicgrasp``: the SDK on the command line.

mimicgrasp grasp sphere --scale 0.75 -o grasp.glb      (format from the suffix)
mimicgrasp grasp box --size 0.05 0.05 0.12 --orientation 0 0 0 1 -o box.glb
mimicgrasp batch objects.csv -o out/ --format glb       (CSV with a header row: BATCH_COLUMNS)
mimicgrasp policies
mimicgrasp health
"""

from __future__ import annotations

import argparse
import csv
import json
import struct
import sys
from pathlib import Path
from typing import Any

from mimicgrasp.wire import APPROACHES, GraspRequest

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


def cmd_grasp(c: GraspClient, a: argparse.Namespace) -> int:
    kw = {
        "size": a.size,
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
    }
    out = Path(a.output)
    if out.suffix.lower() == ".glb":
        c.save_glb(out, a.shape, a.scale, **kw)
        metrics = _metrics_of_glb(out.read_bytes())
    elif out.suffix.lower() == ".json":
        res = c.grasp(a.shape, a.scale, **kw)
        out.write_text(res.response.model_dump_json())
        metrics = res.response.metrics.model_dump()
    else:
        print(f"error: output must end in .glb or .json, got {out.name!r}", file=sys.stderr)
        return 2
    print(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in metrics.items() if k != "fingertip_contacts"))
    return 0


# The batch CSV's columns (a header row names them, in any order): shape is required; each
# row gives the paper's scale or the shape's size fields (docs/API.md "Objects"); size and
# orientation are several numbers in one cell ("0.05 0.05 0.12"); a column left empty in a
# row takes the request's default.
BATCH_COLUMNS = (
    "shape",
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
_REQUIRED_COLUMNS = ("shape",)
# Where each request field comes from (the field's dotted name in the server's problem).
_COLUMN_OF_FIELD = {
    "object.shape": "shape",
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


def _request_of_row(path: Path, row: int, cells: dict[str, str]) -> GraspRequest:
    def get(column: str, parse: Any, default: Any) -> Any:
        text = (cells.get(column) or "").strip()
        return _cell(path, row, column, text, parse) if text else default

    try:
        return GraspClient.build_request(
            (cells.get("shape") or "").strip(),
            get("scale", float, None),
            size=get("size", _numbers, None),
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
    except MimicGraspClientError as exc:
        problem = getattr(exc, "problem", {})
        errors = problem.get("errors") or [{}]
        field = str(errors[0].get("field", ""))
        column = next((c for f, c in _COLUMN_OF_FIELD.items() if field.startswith(f)), field or None)
        raise BatchError(path, row, column, str(errors[0].get("message") or exc)) from None


def _read_batch(path: Path) -> list[tuple[str, GraspRequest]]:
    """(output name, request) for every data row of the CSV at ``path``."""
    items = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = [c.strip() for c in reader.fieldnames or []]
        for column in _REQUIRED_COLUMNS:
            if column not in header:
                raise BatchError(path, 1, column, f"the header row has no {column!r} column: {header}")
        for column in header:
            if column not in BATCH_COLUMNS:
                raise BatchError(path, 1, column, f"unknown column; the columns are {list(BATCH_COLUMNS)}")
        reader.fieldnames = header
        for k, cells in enumerate(reader, start=1):
            row = reader.line_num
            req = _request_of_row(path, row, cells)
            name = (cells.get("name") or "").strip() or f"{k:04d}_{_label(req)}"
            items.append((name, req))
    return items


def _label(req: GraspRequest) -> str:
    """``cube_0.7`` for the paper's form, ``box_0.05x0.05x0.12``, ``cylinder_r0.02_h0.18``."""
    o = req.object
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
    for k, (name, req) in enumerate(items, start=1):
        try:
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
        "shape", help="sphere, cube or cylinder with --scale; box, sphere, cylinder, capsule, ellipsoid"
    )
    g.add_argument("--scale", type=float, help="the paper's lambda (sphere, cube, cylinder)")
    g.add_argument(
        "--size", type=float, nargs=3, metavar=("X", "Y", "Z"), help="box, ellipsoid: full extents, metres"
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
    g.add_argument("-o", "--output", required=True, help="output file, .glb or .json")
    b = sub.add_parser(
        "batch",
        help="grasps for every row of a CSV",
        description="A header row names the columns: "
        + ", ".join(BATCH_COLUMNS)
        + " (shape required, and scale or the shape's size, radius, height; size and orientation:"
        " numbers separated by spaces in one cell; metres, radians; name: the output file's).",
    )
    b.add_argument("csv")
    b.add_argument("-o", "--output", required=True, help="output folder")
    b.add_argument("--format", choices=("json", "glb"), default="json", help="one <name>.json or .glb a row")
    sub.add_parser("policies", help="list the server's policies")
    sub.add_parser("health", help="the server's readiness")
    a = ap.parse_args(argv)
    commands = {"grasp": cmd_grasp, "batch": cmd_batch, "policies": cmd_policies, "health": cmd_health}
    try:
        with GraspClient(a.url, api_key=a.api_key) as c:
            return commands[a.cmd](c, a)
    except MimicGraspClientError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
