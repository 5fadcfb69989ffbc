"""The service layer: policies, one grasp = one closed-loop rollout of the shared core,
responses serialised once (cached by ``cache.py``)."""

from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import orjson

from mimicgrasp.core import animation, gltf
from mimicgrasp.core.approach import Approach, candidates, top
from mimicgrasp.core.errors import InvalidInputError, PolicyOutputError
from mimicgrasp.core.hand import HandSpec
from mimicgrasp.core.joints import DOF_NAMES, FINGERS, JOINT_NAMES
from mimicgrasp.core.mirror import mirror_object, rollout_side
from mimicgrasp.core.objects import MESH, ObjectSpec
from mimicgrasp.core.policy import OnnxPolicy, PolicyLoadError, digest_path, read_regular
from mimicgrasp.core.reference import load_default_reference
from mimicgrasp.core.rollout import RolloutResult
from mimicgrasp.core.scene import build_scene
from mimicgrasp.wire import POLICY_NAME_PATTERN, Conventions, GraspRequest, ObjectRequest

from .errors import ServiceError

log = logging.getLogger("mimicgrasp.server")
_NAME = re.compile(POLICY_NAME_PATTERN)


# The largest model card read; a card is markdown of a few KiB.
MAX_CARD_BYTES = 1 << 20


@dataclass
class LoadedPolicy:
    policy: OnnxPolicy
    card: str | None


def read_card(path: Path) -> str | None:
    """A policy's model card, or None where it has none. PolicyLoadError if it cannot be
    read as UTF-8 text: not a regular file (a directory, a FIFO: never opened blocking),
    unreadable, too large or not UTF-8."""
    if not os.path.lexists(path):
        return None
    data = read_regular(path, MAX_CARD_BYTES)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PolicyLoadError(f"model card {path.name!r} is not UTF-8: {exc}") from exc


class PolicyRegistry:
    """Every ``<name>.onnx`` in one folder, validated against the core at startup: its
    metadata, its recorded digest (``<name>.onnx.sha256``) and its card (``<name>.md``). A
    policy that fails any of them is refused with a log line; the others still serve."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.policies: dict[str, LoadedPolicy] = {}
        self.refused: dict[str, str] = {}
        for path in sorted(folder.glob("*.onnx")):
            try:
                self.policies[path.stem] = self._load(path)
            except PolicyLoadError as exc:
                self.refused[path.stem] = str(exc)
                log.error("policy %s refused: %s", path.name, exc)

    @staticmethod
    def _load(path: Path) -> LoadedPolicy:
        if not _NAME.match(path.stem):
            raise PolicyLoadError(f"name does not match {POLICY_NAME_PATTERN}")
        card = read_card(path.with_suffix(".md"))
        pol = OnnxPolicy(path)
        if pol.info.digest_recorded:
            log.info("policy %s loaded (sha256 %s, as recorded)", path.stem, pol.info.sha256[:12])
        else:
            log.warning(
                "policy %s loaded without a recorded digest (%s): corruption cannot be detected",
                path.stem,
                digest_path(path).name,
            )
        return LoadedPolicy(pol, card)

    def get(self, name: str) -> OnnxPolicy:
        # Names are looked up in the loaded table only, never joined into a path.
        found = self.policies.get(name)
        if found is None:
            raise ServiceError(
                404,
                "Unknown policy",
                f"policy {name!r} is not loaded; expected one of {sorted(self.policies)}",
            )
        return found.policy


def approaches(req: GraspRequest) -> tuple[Approach, ...]:
    """The approaches of the request's kind it may simulate, best first (docs/API.md
    "Approaches"): the first ``max(candidates, attempts)`` of the physics check's order
    (``approach.candidates``: the planner's, then its nudged seats from above), planned for the
    object the right hand simulates (a left hand's is the mirrored one); fewer where there are
    fewer. InvalidInputError (422) where none."""
    obj = object_spec(req.object)
    sim_obj = obj if req.hand.side == "right" else mirror_object(obj)
    found = candidates(sim_obj, HandSpec.from_scale(req.hand.finger_scale), req.approach)
    if not found:
        raise InvalidInputError(
            f"approach: no {req.approach!r} approach reaches this object (the hand would go through "
            "the table, docs/API.md \"Approaches\"); expected 'top' or 'auto' for it"
        )
    return found[: max(req.candidates, req.attempts)]


def simulate(
    req: GraspRequest, policy: OnnxPolicy, deadline: float | None = None, approach: Approach | None = None
) -> RolloutResult:
    """One rollout of ``req`` with ``approach`` (None: the planner's best for it)."""
    obj = object_spec(req.object)
    a = approach or approaches(req)[0]
    try:
        hand = HandSpec.from_scale(req.hand.finger_scale)
        return rollout_side(
            policy, obj, hand, req.hand.side, seed=req.seed, reward=False, deadline=deadline, approach=a
        )
    except PolicyOutputError as exc:
        raise PolicyOutputError(f"policy {policy.info.name!r}: {exc}") from exc


def approach_body(res: RolloutResult, side: str) -> dict[str, object]:
    """The approach ``res`` used, in the request's hand's frame: a left hand's is the mirror
    image of the right hand's that was simulated (x -> -x, rotations reversed)."""
    a = res.approach or top(res.obj, res.hand)
    if side == "left":
        w, x, y, z = a.quat
        a = replace(
            a,
            quat=(w, x, -y, -z),
            grasp_pos=(-a.grasp_pos[0], *a.grasp_pos[1:]),
            direction=(-a.direction[0], *a.direction[1:]),
            azimuth=math.remainder(math.pi - a.azimuth, 2 * math.pi) if a.kind == "side" else a.azimuth,
            roll=-a.roll,
        )
    return a.as_dict()


def candidates_body(results: list[RolloutResult], side: str) -> list[dict[str, object]]:
    return [{"approach": approach_body(r, side), "metrics": metrics_body(r)} for r in results]


def object_spec(o: ObjectRequest) -> ObjectSpec:
    """The core's object for the wire's (the one mapping: the wire's ``size`` is the core's
    ``size_xyz``)."""
    x, y = o.position
    if o.mesh is not None:
        return ObjectSpec(MESH, o.scale, offset=(x, y), yaw=o.yaw, orientation=o.orientation, mesh=o.mesh)
    return ObjectSpec(
        o.shape or "sphere",
        o.scale,
        offset=(x, y),
        yaw=o.yaw,
        size_xyz=o.size,
        radius=o.radius,
        height=o.height,
        orientation=o.orientation,
    )


def _r(a: object, nd: int = 6) -> np.ndarray:
    """Round floats so that responses are compact and byte-stable (orjson writes the array
    as nested lists, the same bytes as Python floats would give)."""
    return np.ascontiguousarray(np.round(np.asarray(a, dtype=np.float64), nd))


def metrics_body(res: RolloutResult) -> dict[str, object]:
    m = res.metrics
    return {
        "sim": round(m.sim, 6),
        "eta": round(m.eta, 6),
        "eta_m_per_lambda": None if m.eta_m_per_lambda is None else round(m.eta_m_per_lambda, 6),
        "contact_time": None if m.contact_time is None else round(m.contact_time, 6),
        "hold_success": m.hold_success,
        "slip_mm": round(m.slip_mm, 3),
        "lift_mm": round(m.lift_mm, 3),
        "max_penetration_mm": round(m.max_penetration_mm, 3),
        "fingertip_contacts": {f: round(v, 4) for f, v in zip(FINGERS, m.fingertip_contacts, strict=True)},
    }


def policy_body(policy: OnnxPolicy) -> dict[str, str]:
    return {"name": policy.info.name, "version": policy.info.version, "sha256": policy.info.sha256}


def _animation(req: GraspRequest, res: RolloutResult) -> animation.Animation:
    quat = (res.approach or top(res.obj, res.hand)).quat
    return animation.from_trajectory(res.trajectory, req.fps, req.hand.side, req.root, quat)


def grasp_glb(
    req: GraspRequest, policy: OnnxPolicy, res: RolloutResult, others: list[RolloutResult] | None = None
) -> bytes:
    """The GLB of ``res`` (the chosen candidate; ``others``: every candidate run, for the
    extras' list)."""
    anim = _animation(req, res)
    extras = {
        "policy": policy_body(policy),
        "request": req.model_dump(mode="json"),
        "metrics": metrics_body(res),
        "approach": approach_body(res, req.hand.side),
        "candidates": candidates_body(others or [res], req.hand.side),
    }
    scene = build_scene(res.hand, res.obj)  # (its object and hand: the same for any approach)
    return gltf.write_glb(scene, anim, req.skeleton, extras, side=req.hand.side, root=req.root)


def grasp_json(
    req: GraspRequest, policy: OnnxPolicy, res: RolloutResult, others: list[RolloutResult] | None = None
) -> bytes:
    """The JSON answer of ``res`` (the chosen candidate; ``others``: every candidate run)."""
    anim = _animation(req, res)
    body: dict[str, object] = {
        "policy": policy_body(policy),
        "seed": req.seed,
        "fps": req.fps,
        "request": req.model_dump(mode="json"),
        "joint_names": list(JOINT_NAMES),
        "dof_names": list(DOF_NAMES),
        "frames": {
            "time": _r(anim.time),
            "dof": _r(anim.dof),
            "euler": _r(anim.euler),
            "joint_quat": _r(anim.joint_quat),
            "wrist_pos": _r(anim.wrist_pos),
            "wrist_quat": _r(anim.wrist_quat),
            "object_pos": _r(anim.object_pos),
            "object_quat": _r(anim.object_quat),
        },
        "metrics": metrics_body(res),
        "approach": approach_body(res, req.hand.side),
        "candidates": candidates_body(others or [res], req.hand.side),
    }
    body["conventions"] = Conventions().model_dump()
    if req.include_reference:
        ref = load_default_reference()
        t = animation.resample_times(ref.duration, req.fps)
        src = np.arange(ref.dof.shape[0]) * (ref.duration / ref.n_steps)
        body["reference"] = {
            "time": _r(t),
            "dof": _r(np.column_stack([np.interp(t, src, ref.dof[:, i]) for i in range(ref.dof.shape[1])])),
        }
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)
