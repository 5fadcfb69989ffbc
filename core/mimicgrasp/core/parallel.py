"""Threads inside a process that runs rollouts: one place decides them.

Every matrix product in the core is tiny (3 x 3 frames, 181 x 20 pose sequences), so BLAS
threads never speed it up; worse, OpenBLAS keeps its idle threads spinning for a while after
each threaded call, and on a 2-core machine that spinning takes the core another worker
process or rollout thread needs (measured: two server workers went from 1.1x to 1.5x the
throughput of one once BLAS kept to one thread). Parallelism lives across rollouts: server
requests, trainer worker processes.
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits


def one_blas_thread() -> None:
    """Limit BLAS to one thread for the rest of this process (call once at its start)."""
    threadpool_limits(limits=1, user_api="blas")
