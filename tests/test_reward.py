"""eq. 4-14 on hand-made inputs whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from mimicgrasp.core.joints import DOF_LOWER, DOF_UPPER, N_DOFS
from mimicgrasp.core.metrics import D_MIN, sequence_similarity
from mimicgrasp.core.reward import (
    MAX_POSE_DEV,
    PAPER_SETTINGS,
    POSE_TOLERANCE_RAD,
    SETTINGS,
    WEIGHTS,
    RewardInputs,
    reward_terms,
)


def _inputs(**over: object) -> RewardInputs:
    tips = np.arange(15, dtype=float).reshape(5, 3) * 0.01
    base: dict[str, object] = {
        "phase": 0.5,
        "dof": np.zeros(N_DOFS),
        "ref_dof": np.zeros(N_DOFS),
        "dof_vel": np.zeros(N_DOFS),
        "ref_dof_vel": np.zeros(N_DOFS),
        "tips": tips,
        "ref_tips": tips.copy(),
        "tip_distance": np.zeros(5),
        "touching": np.ones(5, dtype=bool),
        "centroid_distance": 0.0,
        "finger_length": np.full(5, 0.1),
        "object_size": 0.075,
    }
    base.update(over)
    return RewardInputs(**base)  # type: ignore[arg-type]


def test_perfect_imitation_and_grasp() -> None:
    t = reward_terms(_inputs(), SETTINGS["deepmimic"])
    assert (t["r_p"], t["r_v"], t["r_e"]) == (1.0, 1.0, 1.0)
    assert (t["r_rho"], t["r_c"], t["r_a"]) == (0.0, 0.0, 0.0)
    assert t["total"] == pytest.approx(1.0)


def test_pose_term_reaches_zero_where_eq15_stops_matching() -> None:
    edge = np.full(N_DOFS, POSE_TOLERANCE_RAD)
    assert np.sum(edge**2) == pytest.approx(D_MIN)  # the frame-match boundary of eq. 15
    assert sequence_similarity(0.99 * edge[None], np.zeros((1, N_DOFS))) == 1.0
    t = reward_terms(_inputs(dof=edge), SETTINGS["imitation"])
    assert t["r_p"] == pytest.approx(0.0, abs=1e-12)
    far = reward_terms(_inputs(dof=np.array(DOF_LOWER), ref_dof=np.array(DOF_UPPER)), SETTINGS["imitation"])
    assert far["r_p"] == 0.0  # clipped, never negative
    one = np.zeros(N_DOFS)
    one[5] = 0.3  # one DoF 0.3 rad off: r_p = 1 - 0.3 / max (eq. 7)
    assert reward_terms(_inputs(dof=one), SETTINGS["imitation"])["r_p"] == pytest.approx(
        1 - 0.3 / MAX_POSE_DEV
    )


def test_fingertip_penalty_counts_only_free_fingertips() -> None:
    touching = np.array([True, False, True, False, True])
    dist = np.array([0.0, 0.05, 0.0, 0.10, 0.0])
    t = reward_terms(_inputs(touching=touching, tip_distance=dist), SETTINGS["adaptation"])
    # eq. 11, each distance capped at the object's size (0.075 m here)
    assert t["r_rho"] == pytest.approx(-(0.05 + 0.075) / (5 * 0.075))


@pytest.mark.parametrize(("phase", "expected"), [(0.59, 0.0), (0.6, -0.4), (0.9, -0.4)])
def test_hanging_penalty(phase: float, expected: float) -> None:
    touching = np.array([True, False, True, False, True])
    t = reward_terms(_inputs(phase=phase, touching=touching), SETTINGS["adaptation"])
    assert t["r_a"] == pytest.approx(expected)  # eq. 12: -0.2 per free fingertip after 0.6


def test_centroid_penalty_is_capped() -> None:
    t = reward_terms(_inputs(centroid_distance=10.0), SETTINGS["adaptation"])
    assert t["r_c"] == -1.0
    t = reward_terms(_inputs(centroid_distance=0.05), SETTINGS["adaptation"])
    assert t["r_c"] == pytest.approx(-0.05 / 0.075)  # eq. 13, as eta


@pytest.mark.parametrize(("phase", "w_g"), [(0.0, 0.0), (0.2, 0.5), (0.4, 1.0), (0.8, 1.0)])
def test_eq5_ramp(phase: float, w_g: float) -> None:
    t = reward_terms(_inputs(phase=phase, centroid_distance=0.1), SETTINGS["ours"])
    assert t["w_adaptive"] == pytest.approx(w_g)
    assert t["total"] == pytest.approx(t["imitation"] + w_g * t["adaptive"])


@pytest.mark.parametrize(("drift", "r_h"), [(0.0, 0.0), (0.01, -0.1), (0.05, -0.5), (0.3, -1.0)])
def test_hold_term_scales_the_drift_by_the_lift_height_and_caps(drift: float, r_h: float) -> None:
    held = reward_terms(_inputs(object_drift=drift), SETTINGS["ours-hold"])
    assert held["r_h"] == pytest.approx(r_h)
    w_hold = SETTINGS["ours-hold"].w_hold
    assert held["total"] == pytest.approx(held["imitation"] + held["adaptive"] + w_hold * r_h)
    # The paper's settings weigh it 0: their total stays eq. 4.
    paper = reward_terms(_inputs(object_drift=drift), SETTINGS["ours"])
    assert paper["total"] == pytest.approx(paper["imitation"] + paper["adaptive"])


@pytest.mark.parametrize(
    ("depth", "r_pen"), [(0.0, 0.0), (0.001, 0.0), (0.002, -0.5), (0.003, -1.0), (0.01, -1.0)]
)
def test_penetration_term_is_free_to_1_mm_then_falls_to_minus_1_at_3_mm(depth: float, r_pen: float) -> None:
    grip = reward_terms(_inputs(penetration=depth, object_drift=0.02), SETTINGS["ours-grip"])
    assert grip["r_pen"] == pytest.approx(r_pen)
    w = SETTINGS["ours-grip"]
    expected = grip["imitation"] + grip["adaptive"] + w.w_hold * grip["r_h"] + w.w_pen * r_pen
    assert grip["total"] == pytest.approx(expected)
    # ours-hold and the paper's settings weigh it 0, bit for bit the totals they had.
    for name in ("ours-hold", *PAPER_SETTINGS):
        t = reward_terms(_inputs(penetration=depth, object_drift=0.02), SETTINGS[name])
        w_i, w_g = SETTINGS[name].weights(0.5, WEIGHTS)
        assert t["total"] == w_i * t["imitation"] + w_g * t["adaptive"] + SETTINGS[name].w_hold * t["r_h"]
