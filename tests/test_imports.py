"""Import boundaries: the client pulls in no simulation stack, the server no torch, the core
no web stack."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    ("modules", "forbidden"),
    [
        (
            "mimicgrasp.core.rollout, mimicgrasp.core.baselines, mimicgrasp.core.reference",
            ("torch", "fastapi"),
        ),
        ("mimicgrasp.client, mimicgrasp.client.cli", ("mujoco", "numpy", "onnxruntime", "torch", "fastapi")),
        ("mimicgrasp.server.app", ("torch",)),
    ],
)
def test_import_boundary(modules: str, forbidden: tuple[str, ...]) -> None:
    code = f"import sys, {modules}; bad = [m for m in {forbidden!r} if m in sys.modules]; print(bad)"
    code += "; sys.exit(bool(bad))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
