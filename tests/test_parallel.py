"""How many cores a rollout process may use, the one-BLAS-thread rule, and rollouts in
threads of one process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from mimicgrasp.core.baselines import CurlUntilContactPolicy
from mimicgrasp.core.errors import InvalidInputError
from mimicgrasp.core.hand import HAND_PRESETS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.parallel import available_cores, one_blas_thread
from mimicgrasp.core.policy import OnnxPolicy
from mimicgrasp.core.rollout import RolloutJob, RolloutResult, rollout_many

POLICIES = Path(__file__).parent.parent / "policies"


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


def test_a_mimicgrasp_process_starts_no_blas_worker_thread() -> None:
    """OpenBLAS starts its worker threads when numpy loads unless told not to beforehand; a
    runtime limit leaves them spinning beside every rollout. Importing the core first tells it."""
    code = "import os, mimicgrasp.core, numpy; print(len(os.listdir('/proc/self/task')))"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    bare = subprocess.run(  # the same interpreter, no shell  # nosec B603
        [sys.executable, "-c", code.replace("mimicgrasp.core, ", "")], env=env, capture_output=True, text=True
    )
    ours = subprocess.run(  # nosec B603
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    if os.cpu_count() and os.cpu_count() > 1:  # numpy alone starts workers only with cores to spare
        assert int(bare.stdout) > 1
    assert int(ours.stdout) == 1


def _same(a: RolloutResult, b: RolloutResult) -> bool:
    ta, tb = a.trajectory, b.trajectory
    arrays = ("dof", "palm_pos", "object_pos", "object_quat", "touching", "centroid_distance", "penetration")
    return (
        all(np.array_equal(getattr(ta, k), getattr(tb, k)) for k in arrays)
        and ta.terms.keys() == tb.terms.keys()
        and all(np.array_equal(ta.terms[k], tb.terms[k]) for k in ta.terms)
        and a.metrics == b.metrics
    )


def test_threaded_rollouts_equal_sequential_ones_bit_for_bit() -> None:
    """Four threads on one shared OnnxPolicy and shared scenes: every episode as if alone."""
    policy = OnnxPolicy(POLICIES / "default.onnx")
    jobs = [
        RolloutJob(ObjectSpec(shape, scale), hand, seed=seed, reward=seed % 2 == 0)
        for shape, scale in (("sphere", 0.75), ("cube", 1.0), ("cylinder", 0.3))
        for hand, seed in ((None, 0), (HAND_PRESETS["long"], 1))
    ]
    alone = [rollout_many(lambda: policy, [j], threads=1)[0] for j in jobs]
    threaded = rollout_many(lambda: policy, jobs, threads=4)
    assert [r.seed for r in threaded] == [j.seed for j in jobs]  # in job order
    assert all(_same(a, b) for a, b in zip(alone, threaded, strict=True))
    # and not trivially: the episodes differ from one another
    assert not _same(threaded[0], threaded[1])


def test_threaded_rollouts_give_stateful_policies_one_each() -> None:
    jobs = [RolloutJob(ObjectSpec("sphere", s), seed=k) for k, s in enumerate((0.5, 0.75, 1.0, 1.2))]
    alone = [rollout_many(CurlUntilContactPolicy, [j], threads=1)[0] for j in jobs]
    threaded = rollout_many(CurlUntilContactPolicy, jobs, threads=3)
    assert all(_same(a, b) for a, b in zip(alone, threaded, strict=True))


def test_rollout_many_refuses_no_threads() -> None:
    with pytest.raises(InvalidInputError, match="threads must be at least 1, got 0"):
        rollout_many(CurlUntilContactPolicy, [RolloutJob(ObjectSpec())], threads=0)
