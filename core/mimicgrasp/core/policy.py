"""The policy runtime: ONNX policies checked against the running core, as a ``Policy``.

A policy file carries metadata (``mimicgrasp.*`` keys). ``core_contract()`` is what this
core requires; the exporter writes it and the loader compares it, so a policy trained
against another observation layout, joint order, control rate or reference is refused at
load time with a message naming the difference.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import CONTROL_DT_S, SUBSTEPS, TIMESTEP_S
from .errors import MimicGraspError
from .hand import MAX_DOF_SPEED
from .joints import DOF_NAMES, JOINT_NAMES, N_DOFS
from .observation import OBS_LAYOUT_HASH, OBS_SIZE
from .reference import Reference, load_default_reference

FORMAT = "mimicgrasp-policy/1"
PREFIX = "mimicgrasp."
INPUT_NAME = "obs"
OUTPUT_NAME = "dof_velocity"


class PolicyLoadError(MimicGraspError):
    """A policy file is unreadable, malformed, or was made for another core."""


def reference_digest(ref: Reference) -> str:
    return hashlib.sha256(np.ascontiguousarray(ref.dof, dtype=np.float64).tobytes()).hexdigest()[:16]


def core_contract(reference: Reference | None = None) -> dict[str, str]:
    """The metadata a policy must match to run on this core (values are strings)."""
    ref = reference or load_default_reference()
    return {
        "format": FORMAT,
        "dof_names": json.dumps(list(DOF_NAMES)),
        "joint_names": json.dumps(list(JOINT_NAMES)),
        "obs_size": str(OBS_SIZE),
        "obs_layout_hash": OBS_LAYOUT_HASH,
        "control_dt": repr(CONTROL_DT_S),
        "physics_dt": repr(TIMESTEP_S),
        "substeps": str(SUBSTEPS),
        "max_dof_speed": repr(MAX_DOF_SPEED),
        "reference": f"{ref.name}:{reference_digest(ref)}",
        "action": "DoF velocities, rad/s, joint-table order, clipped to +/- max_dof_speed",
    }


def file_sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class PolicyInfo:
    name: str
    path: str
    sha256: str
    metadata: dict[str, str]

    @property
    def version(self) -> str:
        return self.metadata.get("version", "0")


class OnnxPolicy:
    """Runs an exported policy with onnxruntime on the CPU (one thread by default: the
    server parallelises across requests, not inside one tiny MLP)."""

    def __init__(
        self, path: str | os.PathLike[str], *, threads: int = 1, reference: Reference | None = None
    ) -> None:
        import onnxruntime as ort  # the runtime is only needed where policies run

        p = Path(path)
        try:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
            self._session = ort.InferenceSession(
                str(p), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
            raise PolicyLoadError(f"cannot load policy {p.name!r}: {exc}") from exc
        meta = self._session.get_modelmeta().custom_metadata_map
        found = {k[len(PREFIX) :]: v for k, v in meta.items() if k.startswith(PREFIX)}
        _check_contract(p.name, found, core_contract(reference))
        self._check_io(p.name)
        # The file name is the policy's name (what requests use); the metadata keeps the run's.
        self.info = PolicyInfo(p.stem, str(p), file_sha256(p), found)
        self._ort = ort
        self._local = threading.local()  # each thread's bound buffers for act()

    def _check_io(self, name: str) -> None:
        ins, outs = self._session.get_inputs(), self._session.get_outputs()
        if [i.name for i in ins] != [INPUT_NAME] or [o.name for o in outs] != [OUTPUT_NAME]:
            raise PolicyLoadError(
                f"policy {name!r}: expected one input {INPUT_NAME!r} and one output {OUTPUT_NAME!r}, "
                f"got {[i.name for i in ins]} -> {[o.name for o in outs]}"
            )
        if ins[0].shape[-1] != OBS_SIZE or outs[0].shape[-1] != N_DOFS:
            raise PolicyLoadError(
                f"policy {name!r}: expected shapes [B, {OBS_SIZE}] -> [B, {N_DOFS}], "
                f"got {ins[0].shape} -> {outs[0].shape}"
            )

    def reset(self) -> None:
        return None

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """float [B, 199] -> float64 [B, 20] rad/s."""
        x = np.ascontiguousarray(obs, dtype=np.float32).reshape(-1, OBS_SIZE)
        out: Any = self._session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
        return np.asarray(out, dtype=np.float64)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """float [199] -> float64 [20] rad/s; the same numbers as ``act_batch``.

        One observation per control step is the closed loop's hot path, so it runs through
        an I/O binding onto preallocated buffers (9 us of the 25 a step in session.run's
        argument handling). The buffers belong to the calling thread: the server runs
        rollouts of one policy in several threads."""
        bound = getattr(self._local, "bound", None)
        if bound is None:
            bound = self._local.bound = self._bind()
        x, out, binding = bound
        x[0] = obs
        self._session.run_with_iobinding(binding)
        return out[0].astype(np.float64)

    def _bind(self) -> tuple[np.ndarray, np.ndarray, Any]:
        x = np.zeros((1, OBS_SIZE), dtype=np.float32)
        out = np.zeros((1, N_DOFS), dtype=np.float32)
        binding = self._session.io_binding()
        binding.bind_ortvalue_input(INPUT_NAME, self._ort.OrtValue.ortvalue_from_numpy(x))
        binding.bind_ortvalue_output(OUTPUT_NAME, self._ort.OrtValue.ortvalue_from_numpy(out))
        return x, out, binding


def _check_contract(name: str, found: dict[str, str], expected: dict[str, str]) -> None:
    if found.get("format") != FORMAT:
        raise PolicyLoadError(
            f"policy {name!r} is not a MimicGrasp policy: expected metadata format {FORMAT!r}, "
            f"got {found.get('format')!r}"
        )
    diffs = [f"{k}: expected {v!r}, got {found.get(k)!r}" for k, v in expected.items() if found.get(k) != v]
    if diffs:
        raise PolicyLoadError(f"policy {name!r} was made for another core; " + "; ".join(diffs))
