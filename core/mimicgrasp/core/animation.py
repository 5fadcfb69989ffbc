"""A rollout as an animation: the trajectory resampled to an output frame rate, with the
per-joint rotations every consumer needs (the JSON response and the GLB writer share it).

Quaternions here are (x, y, z, w), glTF's order; MuJoCo's (w, x, y, z) is converted once,
in ``_wxyz_to_xyzw``. Frames: world Z up (the simulation's), metres.

``side="left"``: the trajectory is already the mirrored one (mirror.py); the hand's own
rotations (joint and wrist) are the right hand's reflected through x = 0, ``mirror_quat``.
``root="wrist"``: the wrist stays at the origin (wrist_pos 0) and the object and the table move
relative to it; the wrist's orientation is fixed (its approach's, wrist.PALM_DOWN_QUAT from
above), so that is a translation by minus the wrist's path (docs/API.md "Hand-local clips").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .joints import DOF_EULER_SLOT, N_JOINTS
from .rollout import Trajectory
from .wrist import PALM_DOWN_QUAT


@dataclass(frozen=True)
class Animation:
    """time: float [n] s from 0. dof: [n, 20] rad. euler: [n, 15, 3] rad (X, Y, Z).
    joint_quat: [n, 15, 4] (x, y, z, w). wrist_pos, object_pos: [n, 3] m.
    wrist_quat, object_quat: [n, 4] (x, y, z, w). table_pos: [n, 3] m, the table top's
    centre (0 unless the root is the wrist)."""

    time: np.ndarray
    dof: np.ndarray
    euler: np.ndarray
    joint_quat: np.ndarray
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    table_pos: np.ndarray


def mirror_quat(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) [..., 4] of R -> that of S R S, S = diag(-1, 1, 1): the rotation seen in
    a mirror through x = 0 (a rotation about X stays, about Y or Z reverses)."""
    return q * np.array([1.0, -1.0, -1.0, 1.0])


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs so that consecutive quaternions [n, ..., 4] lie in one hemisphere."""
    if q.shape[0] < 2:
        return q.copy()
    # Frame k flips when the sign changes an odd number of times up to k: the running
    # product of the signs of consecutive dot products (a zero dot product keeps the sign).
    step = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)
    sign = np.concatenate([np.ones((1, *step.shape[1:])), np.cumprod(step, axis=0)])
    return q * sign[..., None]


def euler_from_dof(dof: np.ndarray) -> np.ndarray:
    """[n, 20] rad -> the paper's [n, 15, 3] Euler layout (locked axes 0)."""
    out = np.zeros((dof.shape[0], N_JOINTS, 3))
    for i, (j, slot) in enumerate(DOF_EULER_SLOT):
        out[:, j, slot] = dof[:, i]
    return out


def joint_quats(euler: np.ndarray) -> np.ndarray:
    """[n, 15, 3] -> [n, 15, 4] (x, y, z, w) of R = Rz(r_Z) @ Rx(r_X)."""
    hx, hz = euler[..., 0] / 2, euler[..., 2] / 2
    cx, sx, cz, sz = np.cos(hx), np.sin(hx), np.cos(hz), np.sin(hz)
    # qz * qx with qz = (0, 0, sz, cz) and qx = (sx, 0, 0, cx), Hamilton product.
    return np.stack([cz * sx, sz * sx, sz * cx, cz * cx], axis=-1)


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    lerp = dot > 0.9995
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.where(lerp, 1.0, np.sin(theta))
    w0 = np.where(lerp, 1 - u, np.sin((1 - u) * theta) / sin_t)
    w1 = np.where(lerp, u, np.sin(u * theta) / sin_t)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def resample_times(duration: float, fps: int) -> np.ndarray:
    n = math.floor(duration * fps + 1e-9) + 1
    return np.arange(n) / fps


def from_trajectory(
    traj: Trajectory,
    fps: int,
    side: Literal["right", "left"] = "right",
    root: Literal["world", "wrist"] = "world",
    wrist_quat: tuple[float, ...] = PALM_DOWN_QUAT,
) -> Animation:
    """Resample a control-rate trajectory to ``fps`` (linear; slerp for rotations).
    ``wrist_quat``: (w, x, y, z), the simulated (right) hand's fixed orientation, its
    approach's (approach.Approach.quat; palm down from above)."""
    src = traj.time
    t = resample_times(float(src[-1]), fps)
    idx = np.clip(np.searchsorted(src, t, side="right") - 1, 0, len(src) - 2)
    u = ((t - src[idx]) / (src[idx + 1] - src[idx]))[:, None]

    def lin(a: np.ndarray) -> np.ndarray:
        ui = u.reshape(u.shape[0], *([1] * (a.ndim - 1)))
        return a[idx] * (1 - ui) + a[idx + 1] * ui

    dof = lin(traj.dof)
    euler = euler_from_dof(dof)
    oq = continuous(_wxyz_to_xyzw(traj.object_quat))
    wrist_q = np.tile(_wxyz_to_xyzw(np.array(wrist_quat)), (len(t), 1))
    joint_q = continuous(joint_quats(euler))
    if side == "left":
        wrist_q, joint_q = mirror_quat(wrist_q), mirror_quat(joint_q)
    wrist_pos, object_pos = lin(traj.palm_pos), lin(traj.object_pos)
    table_pos = np.zeros_like(wrist_pos)
    if root == "wrist":
        object_pos, table_pos, wrist_pos = object_pos - wrist_pos, -wrist_pos, np.zeros_like(wrist_pos)
    return Animation(
        time=t,
        dof=dof,
        euler=euler,
        joint_quat=joint_q,
        wrist_pos=wrist_pos,
        wrist_quat=wrist_q,
        object_pos=object_pos,
        object_quat=continuous(_slerp(oq[idx], oq[idx + 1], u)),
        table_pos=table_pos,
    )
