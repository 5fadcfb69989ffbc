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
import stat
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .config import CONTROL_DT_S, SUBSTEPS, TIMESTEP_S
from .errors import InvalidInputError, MimicGraspError
from .hand import MAX_DOF_SPEED
from .joints import DOF_NAMES, JOINT_NAMES, N_DOFS
from .observation import LAYOUT_BY_HASH, LAYOUTS, PAPER, Layout
from .reference import Reference, load_default_reference

if TYPE_CHECKING:
    from .net import PolicyNet

FORMAT = "mimicgrasp-policy/1"
PREFIX = "mimicgrasp."
INPUT_NAME = "obs"
OUTPUT_NAME = "dof_velocity"


class PolicyLoadError(MimicGraspError):
    """A policy file is unreadable, malformed, or was made for another core."""


def reference_digest(ref: Reference) -> str:
    return hashlib.sha256(np.ascontiguousarray(ref.dof, dtype=np.float64).tobytes()).hexdigest()[:16]


def core_contract(reference: Reference | None = None, layout: Layout = PAPER) -> dict[str, str]:
    """The metadata a policy of observation ``layout`` must match to run on this core
    (values are strings)."""
    ref = reference or load_default_reference()
    return {
        "format": FORMAT,
        "dof_names": json.dumps(list(DOF_NAMES)),
        "joint_names": json.dumps(list(JOINT_NAMES)),
        "obs_size": str(layout.size),
        "obs_layout_hash": layout.hash,
        "control_dt": repr(CONTROL_DT_S),
        "physics_dt": repr(TIMESTEP_S),
        "substeps": str(SUBSTEPS),
        "max_dof_speed": repr(MAX_DOF_SPEED),
        "reference": f"{ref.name}:{reference_digest(ref)}",
        "action": "DoF velocities, rad/s, joint-table order, clipped to +/- max_dof_speed",
    }


# The contract's keys that name the physics under the control steps.
PHYSICS_KEYS = frozenset({"physics_dt", "substeps"})


def file_sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# The largest policy file read (the shipped ones are well under 1 MiB).
MAX_POLICY_BYTES = 256 << 20
# A policy's digest lies beside it, ``<name>.onnx.sha256`` in sha256sum's format: the file
# cannot hold its own digest. The exporter writes it (``record_digest``); loading refuses a
# file that does not match it.
DIGEST_SUFFIX = ".sha256"


def read_regular(path: str | os.PathLike[str], limit: int) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes, without ever blocking: it is
    opened with O_NONBLOCK (a FIFO opens at once instead of waiting for a writer) and
    refused unless fstat says it is a regular file. PolicyLoadError names the reason."""
    name = Path(path).name
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise PolicyLoadError(f"cannot read {name!r}: {exc.strerror}") from exc
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise PolicyLoadError(f"cannot read {name!r}: not a regular file")
        if st.st_size > limit:
            raise PolicyLoadError(f"cannot read {name!r}: {st.st_size} bytes, over {limit}")
        chunks = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        return b"".join(chunks)
    except OSError as exc:
        raise PolicyLoadError(f"cannot read {name!r}: {exc.strerror}") from exc
    finally:
        os.close(fd)


def digest_path(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    return p.with_name(p.name + DIGEST_SUFFIX)


def record_digest(path: str | os.PathLike[str]) -> Path:
    """Write ``<path>.sha256`` for the policy file at ``path`` (``sha256sum -c`` reads it)."""
    out = digest_path(path)
    out.write_text(f"{file_sha256(path)}  {Path(path).name}\n")
    return out


def recorded_digest(path: str | os.PathLike[str]) -> str | None:
    """The sha256 recorded beside the policy at ``path``, or None where none is."""
    side = digest_path(path)
    if not os.path.lexists(side):
        return None
    text = read_regular(side, 4096).decode("ascii", "replace")
    digest = text.split(maxsplit=1)[0].lower() if text.strip() else ""
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        raise PolicyLoadError(f"{side.name}: expected a sha256 (64 hex digits), got {text[:80]!r}")
    return digest


@dataclass(frozen=True)
class PolicyInfo:
    name: str
    path: str
    sha256: str
    metadata: dict[str, str]
    digest_recorded: bool = False

    @property
    def version(self) -> str:
        return self.metadata.get("version", "0")


class OnnxPolicy:
    """Runs an exported policy with onnxruntime on the CPU (one thread by default: the
    server parallelises across requests, not inside one tiny MLP)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        threads: int = 1,
        reference: Reference | None = None,
        unchecked: frozenset[str] = frozenset(),
    ) -> None:
        """``unchecked``: keys of ``core_contract()`` not compared (a distillation teacher's
        physics step, PHYSICS_KEYS: it labels states at the control rate, whatever physics
        lies under them)."""
        import onnxruntime as ort  # the runtime is only needed where policies run

        p = Path(path)
        # One read: the bytes checked against the recorded digest are the bytes loaded.
        try:
            data = read_regular(p, MAX_POLICY_BYTES)
        except PolicyLoadError as exc:
            raise PolicyLoadError(f"cannot load policy {p.name!r}: {exc}") from exc
        sha = hashlib.sha256(data).hexdigest()
        want = recorded_digest(p)
        if want is not None and want != sha:
            raise PolicyLoadError(
                f"policy {p.name!r}: sha256 {sha[:16]}... does not match the digest recorded at "
                f"export ({digest_path(p).name}: {want[:16]}...); the file is corrupt or was changed"
            )
        try:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
            self._session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
            raise PolicyLoadError(f"cannot load policy {p.name!r}: {exc}") from exc
        meta = self._session.get_modelmeta().custom_metadata_map
        found = {k[len(PREFIX) :]: v for k, v in meta.items() if k.startswith(PREFIX)}
        self.layout = _layout_of(p.name, found)
        expected = {k: v for k, v in core_contract(reference, self.layout).items() if k not in unchecked}
        _check_contract(p.name, found, expected)
        self._check_io(p.name)
        # The exporter's graph runs in the compiled step (net.py), checked against onnxruntime.
        self.net = _compiled_net(p.name, data, self._session)
        # The file name is the policy's name (what requests use); the metadata keeps the run's.
        self.info = PolicyInfo(p.stem, str(p), sha, found, digest_recorded=want is not None)
        self._ort = ort
        self._local = threading.local()  # each thread's bound buffers for act()

    def _check_io(self, name: str) -> None:
        ins, outs = self._session.get_inputs(), self._session.get_outputs()
        if [i.name for i in ins] != [INPUT_NAME] or [o.name for o in outs] != [OUTPUT_NAME]:
            raise PolicyLoadError(
                f"policy {name!r}: expected one input {INPUT_NAME!r} and one output {OUTPUT_NAME!r}, "
                f"got {[i.name for i in ins]} -> {[o.name for o in outs]}"
            )
        size = self.layout.size
        if ins[0].shape[-1] != size or outs[0].shape[-1] != N_DOFS:
            raise PolicyLoadError(
                f"policy {name!r}: expected shapes [B, {size}] -> [B, {N_DOFS}], "
                f"got {ins[0].shape} -> {outs[0].shape}"
            )

    def reset(self) -> None:
        return None

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """float [B, layout.size] -> float64 [B, 20] rad/s."""
        if self.net is not None:
            return self.net.act(np.asarray(obs, dtype=np.float64).reshape(-1, self.layout.size))
        x = np.ascontiguousarray(obs, dtype=np.float32).reshape(-1, self.layout.size)
        out: Any = self._session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]
        return np.asarray(out, dtype=np.float64)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """float [layout.size] -> float64 [20] rad/s; the same numbers as ``act_batch``.

        One observation per control step is the closed loop's hot path, so it runs through
        an I/O binding onto preallocated buffers (9 us of the 25 a step in session.run's
        argument handling). The buffers belong to the calling thread: the server runs
        rollouts of one policy in several threads. The exporter's graph runs compiled
        (``net``), and the rollout runs it inside the compiled closed loop."""
        if self.net is not None:
            return self.net.act(obs)
        bound = getattr(self._local, "bound", None)
        if bound is None:
            bound = self._local.bound = self._bind()
        x, out, binding = bound
        x[0] = obs
        self._session.run_with_iobinding(binding)
        return out[0].astype(np.float64)

    def _bind(self) -> tuple[np.ndarray, np.ndarray, Any]:
        x = np.zeros((1, self.layout.size), dtype=np.float32)
        out = np.zeros((1, N_DOFS), dtype=np.float32)
        binding = self._session.io_binding()
        binding.bind_ortvalue_input(INPUT_NAME, self._ort.OrtValue.ortvalue_from_numpy(x))
        binding.bind_ortvalue_output(OUTPUT_NAME, self._ort.OrtValue.ortvalue_from_numpy(out))
        return x, out, binding


def _compiled_net(name: str, data: bytes, session: Any) -> PolicyNet | None:
    """The policy's network in the compiled step if its graph is the exporter's (None for
    any other: onnxruntime runs it), checked against onnxruntime on net.probes."""
    import onnx

    from .net import PARITY_RAD_S, PolicyNet, compile_graph, probes

    graph = compile_graph(onnx.load_from_string(data), INPUT_NAME, OUTPUT_NAME)
    if graph is None:
        return None
    try:
        net = PolicyNet(graph)
    except InvalidInputError as exc:
        raise PolicyLoadError(f"policy {name!r}: {exc}") from exc
    x = probes(graph)
    want = np.asarray(session.run([OUTPUT_NAME], {INPUT_NAME: x})[0], dtype=np.float64)
    got = net.act(x.astype(np.float64))
    both_nan = np.isnan(got) & np.isnan(want)  # a NaN answer is the same answer (it fails later)
    err = float(np.max(np.abs(got - want), initial=0.0, where=~both_nan))
    if not err <= PARITY_RAD_S:  # one NaN alone too
        raise PolicyLoadError(
            f"policy {name!r}: its compiled network differs from onnxruntime by {err:.3g} rad/s "
            f"(at most {PARITY_RAD_S} expected)"
        )
    return net


def _layout_of(name: str, found: dict[str, str]) -> Layout:
    """The observation layout a policy's metadata names; PolicyLoadError for any other."""
    _check_format(name, found)
    layout = LAYOUT_BY_HASH.get(found.get("obs_layout_hash", ""))
    if layout is None:
        known = ", ".join(f"{n} ({lay.hash}, {lay.size} values)" for n, lay in LAYOUTS.items())
        raise PolicyLoadError(
            f"policy {name!r} was made for another observation layout: its obs_layout_hash "
            f"{found.get('obs_layout_hash')!r} ({found.get('obs_size')} values) is none of this "
            f"core's layouts: {known}; retrain or re-export it against this core"
        )
    return layout


def _check_format(name: str, found: dict[str, str]) -> None:
    if found.get("format") != FORMAT:
        raise PolicyLoadError(
            f"policy {name!r} is not a MimicGrasp policy: expected metadata format {FORMAT!r}, "
            f"got {found.get('format')!r}"
        )


def _check_contract(name: str, found: dict[str, str], expected: dict[str, str]) -> None:
    diffs = [f"{k}: expected {v!r}, got {found.get(k)!r}" for k, v in expected.items() if found.get(k) != v]
    if diffs:
        raise PolicyLoadError(f"policy {name!r} was made for another core; " + "; ".join(diffs))
