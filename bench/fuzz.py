"""The long schemathesis run: the real server (uvicorn on loopback, the shipped policies)
against its own OpenAPI document with every check. CI runs a bounded one
(tests/test_reliability.py); this one is for before a release.

Run: .venv/bin/python bench/fuzz.py [--max-examples 300] [--seed 1]
"""

from __future__ import annotations

import argparse
import subprocess  # starts this project's own server and schemathesis  # nosec B404
import sys
from pathlib import Path

from server import server  # bench/server.py: a ready server on a free loopback port


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=Path, default=Path("policies"))
    ap.add_argument("--max-examples", type=int, default=300, help="examples per operation and phase")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    st = Path(sys.executable).parent / "schemathesis"
    with server(args.policies) as base:
        cmd = [str(st), "run", f"{base}/openapi.json", "--checks", "all", "--no-color"]
        opts = ["--max-examples", str(args.max_examples), "--seed", str(args.seed)]
        return subprocess.run([*cmd, *opts], check=False).returncode  # fixed argv  # nosec B603


if __name__ == "__main__":
    sys.exit(main())
