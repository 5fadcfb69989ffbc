"""Physics timestep and control rate, in one place (docs/DESIGN.md "Timing")."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

TIMESTEP_S = 0.004  # physics step (docs/DESIGN.md "Physics cost": 4 ms, not 2)
SUBSTEPS = 5  # physics steps per control step
CONTROL_DT_S = TIMESTEP_S * SUBSTEPS  # 50 Hz: one policy action, one reference frame

# Divergence guard: a finger joint turning faster than this, or any non-finite state, means
# the integration broke down (real fingers peak near 20 rad/s).
MAX_QVEL = 500.0


@dataclass(frozen=True)
class SolverConfig:
    """MuJoCo options. Elliptic friction cones with a high impratio keep grasped objects
    from creeping out of the hand (MuJoCo documentation, "Contact"). Sparse constraint
    Jacobians: the same physics (to rounding) at 0.8x the cost of dense ones, which MuJoCo
    picks for a model this small (docs/DESIGN.md "Physics cost"). The semi-implicit Euler
    integrator (joint damping implicit, the servos' damping explicit): stable at the 4 ms
    step on every grid measured, 0.9x the CPU of implicitfast, the default retrained under
    it (docs/DESIGN.md "The Euler integrator")."""

    integrator: int = int(mujoco.mjtIntegrator.mjINT_EULER)
    cone: int = int(mujoco.mjtCone.mjCONE_ELLIPTIC)
    impratio: float = 10.0
    iterations: int = 50
    ls_iterations: int = 20
    jacobian: int = int(mujoco.mjtJacobian.mjJAC_SPARSE)


SOLVER = SolverConfig()
