"""The observation's constant entries, recorded (docs/METHOD.md "Observation"): 81 of the
199 values never change within an episode, which ones follows from the joint table, and all
but lambda are the same in every episode. A layout or sensing change that makes one of them
move, or another one freeze, fails here."""

from __future__ import annotations

import numpy as np

from mimicgrasp.core import observation as O
from mimicgrasp.core.baselines import CurlUntilContactPolicy, ReplayPolicy
from mimicgrasp.core.hand import HAND_PRESETS
from mimicgrasp.core.joints import JOINTS
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.rollout import rollout

AXES = "xyz"


def _index(field: str, joint: int, axis: int) -> int:
    return int(O.SLICES[field].start) + 3 * joint + axis


def expected() -> tuple[set[int], set[int]]:
    """(always zero, constant within an episode but not zero) from the joint table."""
    zero = set()
    for j, joint in enumerate(JOINTS):
        moving = {d.axis for d in joint.dofs}
        for a, axis in enumerate(AXES):
            if axis not in moving:  # a locked axis: no rotation, no rate
                zero |= {_index("joint_angle", j, a), _index("joint_ang_vel", j, a)}
    # A finger's root joint (its segment 0) is fixed to the palm: its anchor does not move in
    # the hand frame, so its position is the hand's and its velocity is zero (to rounding).
    roots = [j for j, joint in enumerate(JOINTS) if joint.segment == 0]
    fixed = {_index(f, j, a) for f in ("joint_pos", "joint_vel") for j in roots for a in range(3)}
    fixed.add(int(O.SLICES["scale"].start))
    return zero, fixed


def test_the_constant_entries_are_the_locked_axes_the_root_anchors_and_the_scale() -> None:
    zero, fixed = expected()
    assert (len(zero), len(fixed)) == (50, 31)
    episodes = [
        rollout(ReplayPolicy(), ObjectSpec("sphere", 0.75), HAND_PRESETS["normal"], seed=1, record_obs=True),
        rollout(
            CurlUntilContactPolicy(), ObjectSpec("cube", 0.4), HAND_PRESETS["mixed"], seed=2, record_obs=True
        ),
    ]
    constant = set(range(O.OBS_SIZE))
    for res in episodes:
        obs = res.trajectory.obs
        assert obs is not None
        constant &= set(np.nonzero(np.ptp(obs, axis=0) < 1e-9)[0].tolist())
    assert constant == zero | fixed
    both = np.concatenate([res.trajectory.obs for res in episodes])  # type: ignore[misc]
    assert set(np.nonzero(np.all(both == 0.0, axis=0))[0].tolist()) >= zero
    # The roots sit where the palm puts them, whatever the finger scales (these change the
    # segments' lengths only: docs/DESIGN.md "Hand"), so those 30 values are the same for
    # every hand and object: constants of the model. Only lambda differs between episodes.
    first = np.array([res.trajectory.obs[0, sorted(fixed)] for res in episodes])  # type: ignore[index]
    scale = sorted(fixed).index(int(O.SLICES["scale"].start))
    assert np.allclose(np.delete(first[0], scale), np.delete(first[1], scale), atol=1e-12)
    assert first[0, scale] != first[1, scale]
