"""Threads inside a process that runs rollouts: one place decides them.

Every matrix product in the core is tiny (3 x 3 frames, 181 x 20 pose sequences), so BLAS
threads never speed it up; worse, OpenBLAS keeps its idle threads spinning for a while after
each threaded call, and on a 2-core machine that spinning takes the core another worker
process or rollout thread needs (measured: two server workers went from 1.1x to 1.5x the
throughput of one once BLAS kept to one thread). Parallelism lives across rollouts: server
requests, the trainer's environment shards.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from threadpoolctl import threadpool_limits


def one_blas_thread() -> None:
    """Limit BLAS to one thread for the rest of this process (call once at its start)."""
    threadpool_limits(limits=1, user_api="blas")


def available_cores(cgroup_cpu_max: str = "/sys/fs/cgroup/cpu.max") -> int:
    """The cores this process may use: the CPUs it is pinned to, capped by a cgroup v2 CPU
    quota when one is set (a container limited to 2 CPUs on a 64-core node reports 64 from
    ``os.cpu_count()``; running 64 rollouts at once there would only queue them in the
    kernel)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    try:
        quota, period = Path(cgroup_cpu_max).read_text().split()[:2]
        if quota != "max":
            cores = min(cores, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):
        pass  # no cgroup v2 limit readable: the affinity mask is the answer
    return max(1, cores)
