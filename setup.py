"""The one C extension, mimicgrasp.core._step (env.py's sense + observe, compiled); all
other packaging is in pyproject.toml. It builds against the headers and library of the
MuJoCo wheel named in [build-system] (the same version the project pins). It is required:
the compiled step is the one path the environment runs (docs/DESIGN.md "Environment"), so an
install without a C compiler fails here rather than serving at 1.7x the cost."""

from __future__ import annotations

import glob
import os

import mujoco
from setuptools import Extension, setup

_MUJOCO = os.path.dirname(mujoco.__file__)
_LIBS = sorted(glob.glob(os.path.join(_MUJOCO, "libmujoco.so.*")))

setup(
    ext_modules=[
        Extension(
            "mimicgrasp.core._step",
            ["core/mimicgrasp/core/_step.c"],
            include_dirs=[os.path.join(_MUJOCO, "include")],
            # No fused multiply-add contraction: the sums round as numpy's reference does.
            extra_compile_args=["-O2", "-ffp-contract=off", "-std=c11"],
            # libmujoco is the one `import mujoco` loads (env.py imports it first); the rpath
            # also finds it from an installed (non-editable) package.
            extra_link_args=[
                f"-L{_MUJOCO}",
                f"-l:{os.path.basename(_LIBS[0])}",
                "-Wl,-rpath,$ORIGIN/../../mujoco",
            ]
            if _LIBS
            else [],
        )
    ]
)
