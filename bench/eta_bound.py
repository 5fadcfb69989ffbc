"""How low eta (eq. 16) can go while the pose still matches the reference (eq. 15).

eta is read at t', the first moment all five fingertips touch the object. This script asks
the geometry alone: over every hand pose within d_min (0.5 rad^2, the match radius of
eq. 15) of some frame of the default reference, and every placement of a sphere of the
given size that all five fingertip spheres touch (within 2 mm) while no other collider of
the hand sinks more than 2 mm into it or into the table it rests on (parallel to the palm,
as the environment's palm-down grasp has it), what is the least fingertip-centroid offset
over the sphere's diameter? The wrist's path and the physics are left out, so the search
answers for more grasps than the environment allows (``--no-table`` drops the table too).
It is a local search from random starts, so its answer is the least it found, not a
proof. ``--match-radius`` widens the pose's allowance from d_min (a large value frees the
pose altogether).

Run: .venv/bin/python bench/eta_bound.py [--scales 0.5 0.75 1.0] [--restarts 20] (6 minutes)
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from mimicgrasp.core.hand import HandSpec, add_hand
from mimicgrasp.core.joints import DOF_LOWER, DOF_NAMES, DOF_UPPER, FINGERS
from mimicgrasp.core.metrics import D_MIN
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.reference import load_default_reference


class HandFK:
    """The hand alone (palm at the origin: world = hand frame, m) and a free-floating sphere
    of one radius: fingertip centres and signed distances from every hand collider to the
    sphere, at any DoF vector and sphere centre."""

    def __init__(self, hand: HandSpec, radius: float, table: bool = True) -> None:
        spec = mujoco.MjSpec()
        add_hand(spec.worldbody, hand)
        ball = spec.worldbody.add_body(name="ball", mocap=True)
        ball.add_geom(name="ball", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0.0, 0.0])
        if table:
            # The table the sphere rests on, parallel to the palm as in the environment's
            # palm-down grasp: hand +Z (palmar) is world down, so the table lies at the
            # sphere's hand +Z extreme, its normal (the plane's local +Z) towards the hand.
            ball.add_geom(
                name="table",
                type=mujoco.mjtGeom.mjGEOM_PLANE,
                size=[1.0, 1.0, 0.01],
                pos=[0.0, 0.0, radius],
                quat=[0.0, 1.0, 0.0, 0.0],
            )
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.radius = radius
        m = self.model
        self.qadr = np.array(
            [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in DOF_NAMES]
        )
        self.tip = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{f}_tip") for f in FINGERS]
        self.ball = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ball")
        self.table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table") if table else -1
        self.hand_geoms = [g for g in range(m.ngeom) if g not in (self.ball, self.table)]
        self.others = [g for g in self.hand_geoms if g not in self.tip]
        self._fromto = np.empty(6)

    def measure(self, q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(fingertip centres [5, 3], tip-to-sphere distances [5], the other colliders'
        distances to the sphere and every collider's to the table [n]), m."""
        self.data.qpos[self.qadr] = q
        self.data.mocap_pos[0] = p
        mujoco.mj_kinematics(self.model, self.data)
        m, d, ft = self.model, self.data, self._fromto
        dist = [mujoco.mj_geomDistance(m, d, g, self.ball, 1.0, ft) for g in self.tip]
        other = [mujoco.mj_geomDistance(m, d, g, self.ball, 1.0, ft) for g in self.others]
        if self.table >= 0:
            other += [mujoco.mj_geomDistance(m, d, g, self.table, 1.0, ft) for g in self.hand_geoms]
        return d.geom_xpos[self.tip].copy(), np.array(dist), np.array(other)


# A fingertip touches while its distance to the sphere lies in [-PEN_M, 0]; every other
# collider stays out of it by at least -PEN_M (the penetration target of 2 mm).
PEN_M = 0.002


@dataclass(frozen=True)
class Bound:
    eta: float  # least centroid offset over the diameter found
    frame: int  # the reference frame whose match radius held the pose
    deviation: float  # rad^2 from that frame (<= D_MIN)
    worst_tip_mm: float  # the worst tip's distance to the sphere (contact: within 2 mm)
    worst_other_mm: float  # the deepest other collider (palm, phalanges) in the sphere


def _violation(fk: HandFK, dist: np.ndarray, other: np.ndarray) -> float:
    """Squared constraint violation over the squared radius (0 when feasible)."""
    tip = np.maximum(dist, 0.0) + np.maximum(-PEN_M - dist, 0.0)
    rest = np.maximum(-PEN_M - other, 0.0)
    return float(tip @ tip + rest @ rest) / fk.radius**2


def _objective(fk: HandFK, x: np.ndarray, mu: float) -> float:
    tips, dist, other = fk.measure(x[:20], x[20:])
    offset = np.linalg.norm(tips.mean(axis=0) - x[20:])  # equal tip masses: eq. 14 is the mean
    return offset / (2.0 * fk.radius) + mu * _violation(fk, dist, other)


def _project(
    q: np.ndarray, ref_q: np.ndarray, lower: np.ndarray, upper: np.ndarray, radius: float
) -> np.ndarray:
    """Back inside the joint limits and 0.99 ``radius`` rad^2 of ``ref_q``."""
    q = np.clip(q, lower, upper)
    dev = q - ref_q
    sq = float(dev @ dev)
    limit = 0.99 * radius
    if sq > limit:
        q = np.clip(ref_q + dev * np.sqrt(limit / sq), lower, upper)
    return q


def least_eta(
    fk: HandFK,
    ref_q: np.ndarray,
    rng: np.random.Generator,
    *,
    match_radius: float = D_MIN,
    iters: int = 600,
) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(eta, deviation rad^2, tip distances m, other colliders' distances m) at the best pose
    and sphere centre found from one random start near ``ref_q``: projected Adam on finite
    differences, with the constraint penalty tightened from 10 to 10^4 as it goes."""
    lower, upper = np.asarray(DOF_LOWER), np.asarray(DOF_UPPER)
    q = _project(ref_q + rng.normal(0.0, 0.08, ref_q.shape), ref_q, lower, upper, match_radius)
    tips, _, _ = fk.measure(q, np.zeros(3))
    # Start the sphere inside the grasp: behind the fingertips' centroid, towards the thumb
    # (hand -Y) and away from the palm (hand +Z, the palmar side).
    r = fk.radius
    p = tips.mean(axis=0) + rng.uniform([-0.2 * r, -1.0 * r, -0.5 * r], [0.2 * r, -0.3 * r, 0.2 * r])
    x = np.concatenate([q, p])
    scale = np.r_[np.ones(20), np.full(3, 0.05)]  # Adam's step: 0.01 rad, 0.5 mm
    m = np.zeros_like(x)
    v = np.zeros_like(x)
    lr, eps = 0.01, 1e-6
    for it in range(iters):
        mu = 10.0 * 10.0 ** (3.0 * it / iters)
        f0 = _objective(fk, x, mu)
        g = np.empty_like(x)
        for j in range(len(x)):
            y = x.copy()
            y[j] += eps * scale[j]
            g[j] = (_objective(fk, y, mu) - f0) / (eps * scale[j])
        g *= scale
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        x = x - lr * scale * (m / (1 - 0.9 ** (it + 1))) / (np.sqrt(v / (1 - 0.999 ** (it + 1))) + 1e-12)
        x[:20] = _project(x[:20], ref_q, lower, upper, match_radius)
    tips, dist, other = fk.measure(x[:20], x[20:])
    eta = float(np.linalg.norm(tips.mean(axis=0) - x[20:]) / (2.0 * r))
    dev = x[:20] - ref_q
    return eta, float(dev @ dev), dist, other


def bound(
    hand: HandSpec,
    scale: float,
    frames: list[int],
    restarts: int,
    *,
    match_radius: float = D_MIN,
    table: bool = True,
    seed: int = 0,
) -> Bound:
    """The least eta found over ``frames`` of the default reference and ``restarts`` starts
    each, counting only optima that meet the constraints: all five tips in contact (within
    2 mm) and no other collider more than 2 mm inside the sphere."""
    fk = HandFK(hand, ObjectSpec("sphere", scale).size / 2.0, table)
    ref = load_default_reference()
    rng = np.random.default_rng(seed)
    best = Bound(float("inf"), -1, 0.0, 0.0, 0.0)
    for k in frames:
        for _ in range(restarts):
            eta, dev, dist, other = least_eta(fk, ref.dof[k], rng, match_radius=match_radius)
            feasible = dist.max() <= 1e-4 and dist.min() >= -PEN_M - 1e-4 and other.min() >= -PEN_M - 1e-4
            if feasible and eta < best.eta:
                best = Bound(
                    eta, k, dev, float(np.abs(dist).max() * 1e3), float(-min(other.min(), 0.0) * 1e3)
                )
    return best


def closed_pose_fit(hand: HandSpec) -> tuple[float, float]:
    """(radius m, eta) of the ball that the five fingertip spheres of the reference's last
    (closed) pose fit best, in least squares: the reference's own eta, on its own ball."""
    fk = HandFK(hand, 0.05, table=False)
    tips, _, _ = fk.measure(load_default_reference().dof[-1], np.zeros(3))
    radii = np.array([hand.tip_radius(f) for f in FINGERS])

    def residual(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(tips - x[:3], axis=1) - (x[3] + radii)

    x = np.append(tips.mean(axis=0) + np.array([0.0, -0.02, -0.01]), 0.03)
    for _ in range(100):  # Gauss-Newton, finite-difference Jacobian
        r = residual(x)
        jac = np.stack([(residual(x + 1e-7 * e) - r) / 1e-7 for e in np.eye(4)], axis=1)
        x = x - np.linalg.lstsq(jac, r, rcond=None)[0]
    return float(x[3]), float(np.linalg.norm(tips.mean(axis=0) - x[:3]) / (2.0 * x[3]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scales", type=float, nargs="+", default=[0.5, 0.75, 1.0])
    ap.add_argument("--frames", type=int, nargs="+", default=[60, 80, 100, 120, 140, 160, 180])
    ap.add_argument("--restarts", type=int, default=20, help="random starts a frame")
    ap.add_argument("--match-radius", type=float, default=D_MIN, help="rad^2 (eq. 15's d_min: 0.5)")
    ap.add_argument("--no-table", action="store_true", help="leave the table out")
    args = ap.parse_args()
    t0 = time.perf_counter()
    print(
        f"least eta found over poses within {args.match_radius:g} rad^2 of a reference frame, "
        f"spheres touched by all five tips, "
        f"{'no table' if args.no_table else 'on the table'}, standard hand ({args.restarts} starts a frame)"
    )
    columns = ("lambda", "diameter cm", "least eta found", "reference frame", "deviation rad^2")
    print("| " + " | ".join((*columns, "worst tip mm", "deepest other mm")) + " |")
    print("|---|---|---|---|---|---|---|")
    for s in args.scales:
        b = bound(
            HandSpec(), s, args.frames, args.restarts, match_radius=args.match_radius, table=not args.no_table
        )
        d_cm = ObjectSpec("sphere", s).size * 100
        if b.frame < 0:
            print(f"| {s} | {d_cm:.1f} | no pose found with all five tips on the sphere | | | | |")
        else:
            print(
                f"| {s} | {d_cm:.1f} | {b.eta:.1%} | {b.frame} | {b.deviation:.3f} | "
                f"{b.worst_tip_mm:.2f} | {b.worst_other_mm:.2f} |"
            )
    radius, eta = closed_pose_fit(HandSpec())
    print(f"the reference's closed pose on its best-fit ball ({200 * radius:.1f} cm): eta {eta:.1%}")
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
