"""Metrics of METHOD section 10 and the physical checks the paper lacked
(docs/DESIGN.md "Metrics").

- Sim(X, Y) = l / max(n, m) (eq. 15), l the longest common subsequence of frames, two frames
  matching when the sum of squared DoF differences (rad^2, over the 20 DoFs) is below
  D_MIN = 0.5.
- eta = ||dc||_t' / D(lambda) (eq. 16): the fingertip-centroid offset at t', the first
  moment all five fingertips touch, over the object's size at its scale (sphere and cylinder
  diameter, cube edge), which makes eta dimensionless as the paper's division by lambda
  intends (the object's size is lambda times its size at lambda = 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

D_MIN = 0.5  # rad^2 (section 5.1)
SLIP_BOUND_MM = 10.0  # object drift in the hand during the 1 s hold that still counts as held
MIN_LIFT_FRACTION = 0.5  # the object must rise at least half the wrist's lift


def sequence_similarity(x: np.ndarray, y: np.ndarray, d_min: float = D_MIN) -> float:
    """eq. 15 for float [n, k] and [m, k] pose sequences (rad)."""
    if x.shape[0] == 0 or y.shape[0] == 0:
        return 0.0
    diff = x[:, None, :] - y[None, :, :]
    match = np.sum(diff * diff, axis=2) < d_min  # bool [n, m]
    prev = np.zeros(y.shape[0] + 1, dtype=np.int64)
    for i in range(x.shape[0]):
        # LCS row: cur[j] = max(prev[j], cur[j-1], prev[j-1] + match). With
        # cand[j] = max(prev[j], prev[j-1] + match[j-1]), cur is the running max of cand.
        cand = np.maximum(prev[1:], prev[:-1] + match[i])
        prev = np.concatenate([[0], np.maximum.accumulate(cand)])
    return float(prev[-1]) / max(x.shape[0], y.shape[0])


def centroid_offset_ratio(centroid_distance_m: float, object_size_m: float) -> float:
    """eq. 16: ||dc|| at t' over the object's size at its scale (dimensionless)."""
    return centroid_distance_m / object_size_m


@dataclass(frozen=True)
class GraspMetrics:
    sim: float  # eq. 15, fraction 0..1
    eta: float  # eq. 16, fraction
    contact_time: float | None  # t', s; None if the five fingertips never all touched
    all_fingertips_touched: bool
    hold_success: bool
    slip_mm: float  # object displacement in the palm frame from lift start to the end
    hold_slip_mm: float  # the same over the final hold only
    lift_mm: float  # how far the object rose above its resting height at the end
    max_penetration_mm: float  # deepest hand-object interpenetration over the episode
    fingertip_contacts: tuple[float, ...]  # per finger, fraction of post-closing steps touching

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class TrajectoryView:
    """The arrays ``grasp_metrics`` reads, one row per control step 0..n.

    dof: float [n+1, 20] rad. ref_dof: float [n+1, 20] rad. palm_pos, object_pos:
    float [n+1, 3] m world. touching: bool [n+1, 5]. centroid_distance: float [n+1] m.
    penetration: float [n+1] m. phase: float [n+1].
    """

    dof: np.ndarray
    ref_dof: np.ndarray
    palm_pos: np.ndarray
    object_pos: np.ndarray
    touching: np.ndarray
    centroid_distance: np.ndarray
    penetration: np.ndarray
    phase: np.ndarray
    control_dt: float


def grasp_metrics(
    tr: TrajectoryView,
    object_size: float,
    lift_height: float,
    close_end: float,
    lift_start: float,
    lift_end: float,
) -> GraspMetrics:
    all_five = np.all(tr.touching, axis=1)
    first = int(np.argmax(all_five)) if np.any(all_five) else None
    # Without a moment of five contacts, eta is read at the end of the closing phase.
    k_eta = first if first is not None else int(np.searchsorted(tr.phase, close_end))
    k_eta = min(k_eta, len(tr.phase) - 1)
    rel = tr.object_pos - tr.palm_pos  # palm orientation is fixed (the wrist only translates)
    k_lift0 = int(np.searchsorted(tr.phase, lift_start))
    k_lift1 = min(int(np.searchsorted(tr.phase, lift_end)), len(tr.phase) - 1)
    slip = float(np.linalg.norm(rel[-1] - rel[k_lift0])) * 1000.0
    hold_slip = float(np.linalg.norm(rel[-1] - rel[k_lift1])) * 1000.0
    lift = float(tr.object_pos[-1, 2] - tr.object_pos[0, 2])
    held = lift >= MIN_LIFT_FRACTION * lift_height and hold_slip <= SLIP_BOUND_MM
    k_close = int(np.searchsorted(tr.phase, close_end))
    return GraspMetrics(
        sim=sequence_similarity(tr.dof, tr.ref_dof),
        eta=centroid_offset_ratio(float(tr.centroid_distance[k_eta]), object_size),
        contact_time=None if first is None else first * tr.control_dt,
        all_fingertips_touched=first is not None,
        hold_success=bool(held),
        slip_mm=slip,
        hold_slip_mm=hold_slip,
        lift_mm=lift * 1000.0,
        max_penetration_mm=float(np.max(tr.penetration)) * 1000.0,
        fingertip_contacts=tuple(float(v) for v in np.mean(tr.touching[k_close:], axis=0)),
    )
