"""Both baselines complete on the whole grid and report sane metrics."""

from __future__ import annotations

import math

import numpy as np

from mimicgrasp.core.baselines import CONTACT_EPS_M, CurlUntilContactPolicy
from mimicgrasp.core.joints import FINGERS, FLEXION_DOFS, N_DOFS
from mimicgrasp.core.observation import OBS_SIZE, SLICES

from .conftest import baseline_rollout


def test_baselines_complete_and_report_metrics(cell: tuple[str, float, str]) -> None:
    for policy in ("replay", "curl"):
        res = baseline_rollout(policy, *cell)
        m = res.metrics
        assert 0.0 <= m.sim <= 1.0
        assert math.isfinite(m.eta) and m.eta >= 0.0
        assert math.isfinite(m.slip_mm) and m.slip_mm >= 0.0
        assert 0.0 <= m.max_penetration_mm < 50.0
        assert len(m.fingertip_contacts) == len(FINGERS)
        assert all(0.0 <= c <= 1.0 for c in m.fingertip_contacts)
        assert m.all_fingertips_touched == (m.contact_time is not None)
        assert res.trajectory.dof.shape == (res.reference.n_steps + 1, N_DOFS)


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
