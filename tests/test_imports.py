"""The core is importable without torch or any web stack."""

from __future__ import annotations

import subprocess
import sys


def test_core_pulls_in_no_torch_or_onnxruntime() -> None:
    code = (
        "import sys, mimicgrasp.core.rollout, mimicgrasp.core.baselines, mimicgrasp.core.reference; "
        "bad = [m for m in ('torch', 'onnxruntime', 'fastapi') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
