"""The code version that exported policies and evaluation reports name."""

from __future__ import annotations

import subprocess  # git only  # nosec B404
from importlib import metadata as importlib_metadata
from pathlib import Path


def _git(*args: str) -> str:
    return subprocess.run(  # fixed argv, no shell  # nosec B603, B607
        ["git", *args], capture_output=True, text=True, check=True, cwd=Path(__file__).parent
    ).stdout.strip()


def code_version() -> str:
    """``<package version>+<commit>``, with ``.dirty`` when tracked files differ from that
    commit (a run trained then is not exactly that commit's code); ``+unknown`` outside git."""
    version = importlib_metadata.version("mimicgrasp")
    try:
        rev = _git("rev-parse", "--short", "HEAD")
        if _git("status", "--porcelain", "--untracked-files=no"):
            rev += ".dirty"
    except (OSError, subprocess.CalledProcessError):
        rev = "unknown"
    return f"{version}+{rev}"
