"""Metrics of METHOD section 10 and the physical checks the paper lacked
(docs/DESIGN.md "Metrics").

- Sim(X, Y) = l / max(n, m) (eq. 15), l the longest common subsequence of frames, two frames
  matching when the sum of squared DoF differences (rad^2, over the 20 DoFs) is below
  D_MIN = 0.5.
- eta = ||dc||_t' / D(lambda) (eq. 16): the fingertip-centroid offset at t', the first
  moment all five fingertips touch, over the object's size at its scale (sphere and cylinder
  diameter, cube edge), which makes eta dimensionless as the paper's division by lambda
  intends (the object's size is lambda times its size at lambda = 1). For a sized object
  (docs/DESIGN.md "Object model") the size is its characteristic size, the middle of its
  three extents. The paper's own unit, ||dc|| in metres over lambda, is ``eta_m_per_lambda``,
  for the paper's form only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

D_MIN = 0.5  # rad^2 (section 5.1)
SLIP_BOUND_MM = 10.0  # object drift in the hand during the 1 s hold that still counts as held
MIN_LIFT_FRACTION = 0.5  # the object must rise at least half the wrist's lift


# Squared distances within this of d_min are recomputed term by term, so that the fast
# expansion |x|^2 + |y|^2 - 2 x.y never decides a match its rounding could flip.
_NEAR_THRESHOLD = 1e-9


def match_matrix(x: np.ndarray, y: np.ndarray, d_min: float = D_MIN) -> np.ndarray:
    """bool [n, m]: frame i of x matches frame j of y (squared DoF distance below d_min)."""
    d2 = np.sum(x * x, axis=1)[:, None] + np.sum(y * y, axis=1)[None, :] - 2.0 * (x @ y.T)
    near = np.nonzero(np.abs(d2 - d_min) < _NEAR_THRESHOLD * max(1.0, d_min))
    if near[0].size:
        diff = x[near[0]] - y[near[1]]
        d2[near] = np.sum(diff * diff, axis=1)
    return d2 < d_min


def lcs_length(match: np.ndarray) -> int:
    """Longest common subsequence of two sequences given their match matrix bool [n, m].

    Bit-parallel (Allison and Dix 1986; Crochemore et al. 2001): one row of the dynamic
    programme is one m-bit integer, updated in a few word operations. It relies only on
    the recurrence L[i][j] = L[i-1][j-1] + 1 on a match and max(L[i-1][j], L[i][j-1])
    otherwise, so it holds for any match relation, not only equality.
    """
    n, m = match.shape
    if n == 0 or m == 0:
        return 0
    rows = np.packbits(match, axis=1, bitorder="little")
    full = (1 << m) - 1
    v = full
    for row in rows:
        u = v & int.from_bytes(row.tobytes(), "little")
        v = ((v + u) | (v - u)) & full
    return m - v.bit_count()


def sequence_similarity(x: np.ndarray, y: np.ndarray, d_min: float = D_MIN) -> float:
    """eq. 15 for float [n, k] and [m, k] pose sequences (rad)."""
    if x.shape[0] == 0 or y.shape[0] == 0:
        return 0.0
    return lcs_length(match_matrix(x, y, d_min)) / max(x.shape[0], y.shape[0])


def centroid_offset_ratio(centroid_distance_m: float, object_size_m: float) -> float:
    """eq. 16: ||dc|| at t' over the object's size at its scale (dimensionless)."""
    return centroid_distance_m / object_size_m


def phase_grid(n_steps: int) -> np.ndarray:
    """float [n_steps + 1]: the phase k / n of each control step 0..n, as grasp_metrics reads
    it to find the phase markers' steps."""
    return np.arange(n_steps + 1) / n_steps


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
    eta_m_per_lambda: float | None = None  # ||dc|| at t' (m) over lambda; the paper's form only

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
    scale: float | None = None,
) -> GraspMetrics:
    """``object_size``: the object's characteristic size (m); ``scale``: its lambda, for the
    paper's form (None for a sized object: no ``eta_m_per_lambda``)."""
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
        eta_m_per_lambda=None if scale is None else float(tr.centroid_distance[k_eta]) / scale,
    )
