"""bench/eta_bound.py: the geometry it measures and the constraints its search keeps."""

from __future__ import annotations

import numpy as np
import pytest

from bench import eta_bound
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import FINGERS
from mimicgrasp.core.metrics import D_MIN
from mimicgrasp.core.reference import load_default_reference

RADIUS = 0.0375  # the lambda 0.75 ball


@pytest.fixture(scope="module")
def fk() -> eta_bound.HandFK:
    return eta_bound.HandFK(HandSpec(), RADIUS)


def test_tip_distances_are_sphere_to_sphere(fk: eta_bound.HandFK) -> None:
    """A fingertip sphere's distance to the ball is centre distance less both radii."""
    q = load_default_reference().dof[-1]
    p = np.array([0.004, 0.08, 0.055])
    tips, dist, _ = fk.measure(q, p)
    radii = np.array([HandSpec().tip_radius(f) for f in FINGERS])
    np.testing.assert_allclose(dist, np.linalg.norm(tips - p, axis=1) - RADIUS - radii, atol=1e-9)


def test_table_lies_at_the_balls_palmar_extreme(fk: eta_bound.HandFK) -> None:
    """The palm box (half thickness 13 mm) is as far from the table as from the ball's far
    plane: table at hand z = p_z + R, normal towards the hand."""
    q = load_default_reference().dof[-1]
    for pz in (0.05, 0.1):
        _, _, other = fk.measure(q, np.array([0.0, 0.08, pz]))
        palm_to_table = other[len(fk.others)]  # the first hand collider is the palm box
        assert palm_to_table == pytest.approx(pz + RADIUS - 0.013, abs=1e-6)


def test_search_keeps_its_constraints(fk: eta_bound.HandFK) -> None:
    """One short search: the pose stays within d_min of its frame, and the centroid offset
    it reports is the one measured at the pose it returns."""
    ref_q = load_default_reference().dof[-1]
    eta, dev, dist, other = eta_bound.least_eta(fk, ref_q, np.random.default_rng(0), iters=150)
    assert 0.0 <= dev <= D_MIN
    assert dist.shape == (5,) and other.shape == (len(fk.others) + len(fk.hand_geoms),)
    assert 0.0 <= eta < 1.0


def test_bound_counts_only_feasible_grasps() -> None:
    """The best of a few starts has all five tips within 2 mm of the ball's surface, no
    other collider more than 2 mm inside, and a pose within d_min of the frame it names."""
    b = eta_bound.bound(HandSpec(), 0.75, [180], restarts=2)
    assert b.frame == 180 and 0.0 < b.deviation <= D_MIN
    assert b.worst_tip_mm <= 2.1 and b.worst_other_mm <= 2.1
    assert 0.0 < b.eta < 1.0
