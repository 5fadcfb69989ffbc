"""eq. 15 and 16 and the hold checks on sequences whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from mimicgrasp.core.metrics import (
    D_MIN,
    SLIP_BOUND_MM,
    TrajectoryView,
    centroid_offset_ratio,
    grasp_metrics,
    lcs_length,
    match_matrix,
    sequence_similarity,
)


def _lcs_reference(match: np.ndarray) -> int:
    n, m = match.shape
    table = np.zeros((n + 1, m + 1), dtype=int)
    for i in range(n):
        for j in range(m):
            table[i + 1, j + 1] = table[i, j] + 1 if match[i, j] else max(table[i, j + 1], table[i + 1, j])
    return int(table[n, m])


def test_identical_sequences_score_one() -> None:
    y = np.random.default_rng(0).normal(size=(50, 20))
    assert sequence_similarity(y, y) == 1.0


def test_known_lcs() -> None:
    # Frames as 1-D "poses": values far apart never match, equal ones do.
    x = np.array([[0.0], [10.0], [20.0], [30.0]])
    y = np.array([[0.0], [20.0], [99.0], [30.0], [40.0], [50.0]])
    assert sequence_similarity(x, y) == pytest.approx(3 / 6)  # LCS 0, 20, 30; max(n, m) = 6


def test_threshold_is_sum_of_squares_below_d_min() -> None:
    y = np.zeros((1, 20))
    just_in = np.full((1, 20), np.sqrt(0.99 * D_MIN / 20))
    just_out = np.full((1, 20), np.sqrt(1.01 * D_MIN / 20))
    assert sequence_similarity(just_in, y) == 1.0
    assert sequence_similarity(just_out, y) == 0.0


def test_vectorised_lcs_matches_textbook_dp() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.integers(0, 4, size=(rng.integers(1, 30), 1)).astype(float)
        y = rng.integers(0, 4, size=(rng.integers(1, 30), 1)).astype(float)
        match = np.abs(x - y.T) < 1e-9
        expected = _lcs_reference(match) / max(len(x), len(y))
        assert sequence_similarity(x, y) == pytest.approx(expected)


def test_eta_divides_by_size() -> None:
    assert centroid_offset_ratio(0.0015, 0.075) == pytest.approx(0.02)


def _view(n: int = 101, obj_rise: float = 0.1, drift: float = 0.0) -> TrajectoryView:
    phase = np.linspace(0, 1, n)
    lift = np.clip((phase - 0.5) / 0.2, 0, 1) * 0.1
    palm = np.column_stack([np.zeros(n), np.zeros(n), 0.1 + lift])
    obj = np.column_stack([np.zeros(n), np.zeros(n), 0.03 + lift * obj_rise / 0.1])
    obj[phase > 0.7, 0] += np.linspace(0, drift, int(np.sum(phase > 0.7)))
    touching = np.zeros((n, 5), dtype=bool)
    touching[40:] = True
    return TrajectoryView(
        dof=np.zeros((n, 20)),
        ref_dof=np.zeros((n, 20)),
        palm_pos=palm,
        object_pos=obj,
        touching=touching,
        centroid_distance=np.full(n, 0.003),
        penetration=np.full(n, 0.0005),
        phase=phase,
        control_dt=0.02,
    )


def test_held_object() -> None:
    m = grasp_metrics(_view(), 0.1, 0.1, 0.3, 0.5, 0.7)
    assert m.hold_success and m.all_fingertips_touched
    assert m.contact_time == pytest.approx(40 * 0.02)
    assert m.eta == pytest.approx(0.03)
    assert m.slip_mm == pytest.approx(0.0, abs=1e-9)
    assert m.max_penetration_mm == pytest.approx(0.5)
    assert m.fingertip_contacts == pytest.approx((61 / 71,) * 5)  # touching from step 40 of 30..100


def test_dropped_or_slipping_object_fails() -> None:
    assert not grasp_metrics(_view(obj_rise=0.0), 0.1, 0.1, 0.3, 0.5, 0.7).hold_success
    slipping = grasp_metrics(_view(drift=2 * SLIP_BOUND_MM / 1000), 0.1, 0.1, 0.3, 0.5, 0.7)
    assert not slipping.hold_success
    assert slipping.hold_slip_mm == pytest.approx(2 * SLIP_BOUND_MM, rel=1e-6)


def test_bit_parallel_lcs_on_arbitrary_match_relations() -> None:
    # Not only equality: any boolean matrix, including non-transitive ones.
    rng = np.random.default_rng(2)
    for _ in range(300):
        n, m = rng.integers(0, 40, size=2)
        match = rng.uniform(size=(n, m)) < rng.uniform()
        assert lcs_length(match) == _lcs_reference(match)


def test_match_matrix_agrees_with_term_by_term_distances_at_the_threshold() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 0.2, size=(60, 20))
    # Frames placed exactly at, just inside and just outside the threshold from x's.
    direction = rng.normal(size=(60, 20))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = np.sqrt(D_MIN) * (1.0 + rng.choice([-1e-12, 0.0, 1e-12, -1e-3, 1e-3], size=(60, 1)))
    y = x + direction * radius
    diff = x[:, None, :] - y[None, :, :]
    assert np.array_equal(match_matrix(x, y), np.sum(diff * diff, axis=2) < D_MIN)
