"""Every benchmark figure the issues ask for, in one run on this machine, each ratio
measured side by side (bench/core.py, bench/trainer.py, bench/server.py do the measuring).
The README quotes this script's latest output.

Run: make bench   (or: .venv/bin/pip install -e '.[bench]' && .venv/bin/python bench/all.py)
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess  # git rev-parse for the header  # nosec B404
from pathlib import Path

import mujoco

import core
import server
import trainer


def _commit() -> str:
    try:
        out = subprocess.run(  # fixed argv, no shell  # nosec B603 B607
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=Path, default=Path("policies"))
    ap.add_argument("--updates", type=int, default=3, help="trainer: updates per measurement")
    ap.add_argument("--requests", type=int, default=40, help="server: requests per latency figure")
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"# bench/all.py, {when}, commit {_commit()}")
    print(f"machine: {cpu}, {os.cpu_count()} cores, mujoco {mujoco.__version__}")
    print("\n## core (bench/core.py)")
    for line in core.figures():
        print(line)
    print("\n## service (bench/server.py)")
    for line in server.report(server.measure(args.policies, args.requests, 5000)):
        print(line)
    print("\n## trainer (bench/trainer.py)")
    for line in trainer.report(trainer.measure(args.updates)):
        print(line)


if __name__ == "__main__":
    main()
