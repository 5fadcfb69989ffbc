"""Every benchmark figure the issues ask for, in one run on this machine, each ratio
measured side by side (bench/core.py, bench/trainer.py, bench/server.py do the measuring).
``--out`` writes the output as a markdown page: docs/BENCH.md is this script's latest run.

Run: make bench   (or: pip install -e '.[bench]' && python bench/all.py --out docs/BENCH.md)
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess  # git rev-parse for the header  # nosec B404
from collections.abc import Callable, Iterable, Iterator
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


SECTIONS = ("core", "service", "trainer")


def _sections(args: argparse.Namespace) -> dict[str, tuple[str, Callable[[], Iterable[str]]]]:
    return {
        "core": ("bench/core.py", core.figures),
        "service": (
            "bench/server.py",
            lambda: server.report(server.measure(args.policies, args.requests, 5000)),
        ),
        "trainer": ("bench/trainer.py", lambda: trainer.report(trainer.measure(args.updates))),
    }


def run(args: argparse.Namespace) -> Iterator[str]:
    """The output, line by line, as each section is measured."""
    cpu = platform.processor() or platform.machine()
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    yield f"# bench/all.py, {when}, commit {_commit()}"
    yield f"machine: {cpu}, {os.cpu_count()} cores, mujoco {mujoco.__version__}"
    sections = _sections(args)
    for name in args.sections:
        script, figures = sections[name]
        yield ""
        yield f"## {name} ({script})"
        yield from figures()


def page(lines: Iterable[str]) -> str:
    """docs/BENCH.md: the output verbatim, under a header saying how it was made."""
    body = "\n".join(lines)
    return (
        "# Benchmarks\n\n"
        "Written by `make bench` (`bench/all.py --out docs/BENCH.md`); do not edit by hand. Every\n"
        "ratio is measured side by side in one run: the machine's absolute rates drift by tens of\n"
        "percent within minutes, so read the ratios. What each figure measures is in the docstrings\n"
        "of `bench/core.py`, `bench/server.py` and `bench/trainer.py`.\n\n"
        f"```\n{body}\n```\n"
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", type=Path, default=Path("policies"))
    ap.add_argument("--updates", type=int, default=3, help="trainer: updates per measurement")
    ap.add_argument("--requests", type=int, default=40, help="server: requests per latency figure")
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--out", type=Path, help="also write the output as this markdown page")
    args = ap.parse_args(argv)
    lines = []
    for line in run(args):
        print(line, flush=True)
        lines.append(line)
    if args.out:
        args.out.write_text(page(lines))


if __name__ == "__main__":
    main()
