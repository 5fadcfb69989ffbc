"""MimicGrasp's simulation core: hand, objects, reference motion, environment, reward,
metrics and the one closed-loop rollout. The trainer and the server both run on it."""

import os

# BLAS on one thread in every MimicGrasp process and the processes it starts: parallelism is
# across rollouts (parallel.py). OpenBLAS reads this only when numpy loads; limiting it later
# (threadpoolctl) leaves its worker thread spinning beside every rollout, 0.6x more CPU a
# served grasp (docs/DESIGN.md "Physics cost"). setdefault: a caller's own choice stands.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
