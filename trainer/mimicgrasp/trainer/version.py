"""The code version that exported policies and evaluation reports name."""

from __future__ import annotations

import subprocess  # git rev-parse only  # nosec B404
from importlib import metadata as importlib_metadata
from pathlib import Path


def code_version() -> str:
    version = importlib_metadata.version("mimicgrasp")
    try:
        rev = subprocess.run(  # fixed argv, no shell  # nosec B603, B607
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        rev = "unknown"
    return f"{version}+{rev}"
