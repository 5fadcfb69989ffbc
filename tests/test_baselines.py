"""Both baselines complete on the whole grid, and their metrics are what the trajectory says."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mimicgrasp.core.baselines import CONTACT_EPS_M, CurlUntilContactPolicy
from mimicgrasp.core.joints import FINGERS, FLEXION_DOFS, N_DOFS
from mimicgrasp.core.metrics import MIN_LIFT_FRACTION, sequence_similarity
from mimicgrasp.core.observation import OBS_SIZE, SLICES
from mimicgrasp.core.wrist import LIFT_HEIGHT_M

from .conftest import baseline_rollout


def test_baselines_complete_and_report_metrics(cell: tuple[str, float, str]) -> None:
    for policy in ("replay", "curl"):
        res = baseline_rollout(policy, *cell)
        m, tr = res.metrics, res.trajectory
        assert tr.dof.shape == (res.reference.n_steps + 1, N_DOFS)
        # Sim is eq. 15 of the episode's own sequence against the reference (recomputed).
        assert m.sim == sequence_similarity(tr.dof, res.reference.dof)
        # The lift is the object's rise over the episode; a hold needs half the wrist's lift.
        assert m.lift_mm == pytest.approx(1000.0 * (tr.object_pos[-1, 2] - tr.object_pos[0, 2]))
        assert not m.hold_success or m.lift_mm >= 1000.0 * MIN_LIFT_FRACTION * LIFT_HEIGHT_M
        assert math.isfinite(m.eta) and math.isfinite(m.slip_mm)
        assert m.max_penetration_mm < 50.0  # physics that held together: no hand inside the object
        assert len(m.fingertip_contacts) == len(FINGERS)
        assert m.all_fingertips_touched == (m.contact_time is not None)


def test_curl_stops_a_finger_once_its_tip_touches() -> None:
    pol = CurlUntilContactPolicy()
    pol.reset()
    obs = np.zeros(OBS_SIZE)
    obs[SLICES["phase"]] = 0.5
    tips = np.full((5, 3), 0.05)
    tips[1] = 0.0  # the index fingertip touches
    obs[SLICES["tip_to_surface"]] = tips.ravel()
    act = pol.act(obs)
    assert np.all(act[list(FLEXION_DOFS["index"])] == 0.0)
    assert np.all(act[list(FLEXION_DOFS["middle"])] > 0.0)
    tips[1] = 10 * CONTACT_EPS_M  # it stays stopped even if the object moves away
    obs[SLICES["tip_to_surface"]] = tips.ravel()
    assert np.all(pol.act(obs)[list(FLEXION_DOFS["index"])] == 0.0)


def test_curl_grasps_the_median_sphere() -> None:
    m = baseline_rollout("curl", "sphere", 0.75, "normal").metrics
    assert m.all_fingertips_touched
    assert m.lift_mm > 50.0
