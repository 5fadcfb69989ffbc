"""``mimicgrasp``: the SDK on the command line.

mimicgrasp grasp sphere --scale 0.75 -o grasp.glb      (format from the suffix)
mimicgrasp batch objects.csv -o out/                    (CSV: shape,scale[,finger_scale,seed,policy,fps,name])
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

from mimicgrasp.wire import GraspRequest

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


def cmd_grasp(c: GraspClient, a: argparse.Namespace) -> int:
    kw = {
        "finger_scale": _finger_scale(a.finger_scale),
        "seed": a.seed,
        "policy": a.policy,
        "fps": a.fps,
        "skeleton": a.skeleton,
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


def _read_batch(path: Path) -> list[tuple[str, GraspRequest]]:
    items = []
    with path.open(newline="") as f:
        for i, row in enumerate(csv.DictReader(f), start=1):
            name = row.get("name") or f"{i:04d}_{row.get('shape')}_{row.get('scale')}"
            req = GraspClient.build_request(
                str(row.get("shape", "")),
                float(row.get("scale") or "nan"),
                finger_scale=_finger_scale(row.get("finger_scale") or "1.0"),
                seed=int(row.get("seed") or 0),
                policy=row.get("policy") or "default",
                fps=int(row.get("fps") or 30),
            )
            items.append((name, req))
    return items


def cmd_batch(c: GraspClient, a: argparse.Namespace) -> int:
    try:
        items = _read_batch(Path(a.csv))
    except (MimicGraspClientError, ValueError) as exc:
        print(f"error in {a.csv}: {exc}", file=sys.stderr)
        return 2
    out = Path(a.output)
    out.mkdir(parents=True, exist_ok=True)
    failed = 0
    rows = []
    for k, (name, req) in enumerate(items, start=1):
        results = c.grasp_many([req], concurrency=1)
        res = results[0]
        if isinstance(res, MimicGraspClientError):
            failed += 1
            rows.append((name, f"FAILED: {res}"))
        else:
            (out / f"{name}.json").write_text(res.response.model_dump_json())
            m = res.response.metrics
            rows.append(
                (
                    name,
                    f"sim {m.sim:.1%}  eta {m.eta:.1%}  hold {'yes' if m.hold_success else 'no'}  "
                    f"penetration {m.max_penetration_mm:.1f} mm",
                )
            )
        bar = "#" * (30 * k // len(items))
        print(f"\r[{bar:<30}] {k}/{len(items)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    width = max((len(n) for n, _ in rows), default=4)
    for name, text in rows:
        print(f"{name:<{width}}  {text}")
    print(f"{len(items) - failed} succeeded, {failed} failed")
    return 1 if failed else 0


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
    g.add_argument("shape", help="sphere, cube or cylinder")
    g.add_argument("--scale", type=float, required=True, help="the paper's lambda")
    g.add_argument("--finger-scale", default="1.0", help="a number, or JSON: 5 numbers or 5 lists of 3")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--policy", default="default")
    g.add_argument("--fps", type=int, default=30)
    g.add_argument("--skeleton", default="native", help="GLB bone names: native or mixamo")
    g.add_argument("-o", "--output", required=True, help="output file, .glb or .json")
    b = sub.add_parser("batch", help="grasps for every row of a CSV")
    b.add_argument("csv")
    b.add_argument("-o", "--output", required=True, help="output folder")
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
