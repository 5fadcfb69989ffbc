"""How many cores a rollout process may use, and the one-BLAS-thread rule."""

from __future__ import annotations

import os
from pathlib import Path

from threadpoolctl import threadpool_info

from mimicgrasp.core.parallel import available_cores, one_blas_thread


def test_a_cgroup_quota_caps_the_cores(tmp_path: Path) -> None:
    pinned = len(os.sched_getaffinity(0))
    f = tmp_path / "cpu.max"
    f.write_text("150000 100000\n")  # 1.5 CPUs -> 2 rollouts, unless fewer are pinned
    assert available_cores(str(f)) == min(pinned, 2)
    f.write_text("50000 100000\n")  # half a CPU still runs one
    assert available_cores(str(f)) == 1
    f.write_text("max 100000\n")  # no quota
    assert available_cores(str(f)) == pinned
    assert available_cores(str(tmp_path / "missing")) == pinned
    f.write_text("garbage")
    assert available_cores(str(f)) == pinned


def test_one_blas_thread_limits_blas() -> None:
    one_blas_thread()
    blas = [p for p in threadpool_info() if p["user_api"] == "blas"]
    assert blas and all(p["num_threads"] == 1 for p in blas)
