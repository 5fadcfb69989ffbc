"""Scripted baselines in the ``Policy`` interface: the honest comparison points for a
learned policy (docs/DESIGN.md "Baselines")."""

from __future__ import annotations

import numpy as np

from .config import CONTROL_DT_S
from .joints import FINGERS, FLEXION_DOFS, N_DOFS
from .observation import field
from .reference import Reference, load_default_reference

CURL_SPEED = 2.0  # rad/s per flexion DoF, a brisk human closing speed
CONTACT_EPS_M = 1e-3  # a fingertip this close to the surface counts as touching


def _step_index(obs: np.ndarray, ref: Reference) -> int:
    return round(float(field(obs, "phase")[0]) * ref.n_steps)


class ReplayPolicy:
    """Open-loop replay: commands exactly the reference's velocities, ignoring the object."""

    def __init__(self, reference: Reference | None = None) -> None:
        self.ref = reference or load_default_reference()

    def reset(self) -> None:
        return None

    def act(self, obs: np.ndarray) -> np.ndarray:
        k = min(_step_index(obs, self.ref), self.ref.n_steps - 1)
        return (self.ref.dof[k + 1] - self.ref.dof[k]) / CONTROL_DT_S


class CurlUntilContactPolicy:
    """What VR toolkits do: follow the reference's approach and pre-shape, then close every
    finger's flexion DoFs at a constant speed until its fingertip touches the object, and
    stop that finger there for the rest of the episode."""

    def __init__(self, reference: Reference | None = None, speed: float = CURL_SPEED) -> None:
        self.ref = reference or load_default_reference()
        self.speed = speed
        self.replay = ReplayPolicy(self.ref)
        self.stopped = np.zeros(len(FINGERS), dtype=bool)

    def reset(self) -> None:
        self.stopped[:] = False

    def act(self, obs: np.ndarray) -> np.ndarray:
        phase = float(field(obs, "phase")[0])
        if phase < self.ref.timeline.close_start:
            return self.replay.act(obs)
        gap = np.linalg.norm(field(obs, "tip_to_surface"), axis=1)
        self.stopped |= gap <= CONTACT_EPS_M
        out = np.zeros(N_DOFS)
        for i, finger in enumerate(FINGERS):
            if not self.stopped[i]:
                out[list(FLEXION_DOFS[finger])] = self.speed
        return out


BASELINES = {"replay": ReplayPolicy, "curl": CurlUntilContactPolicy}
