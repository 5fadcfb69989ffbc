"""The policy network in the compiled step: the graph that trainer/export.py writes, run by
_step.c (``net_forward``) instead of onnxruntime, inside the closed loop (``env.run``).

A served grasp calls its policy 180 times on one observation; onnxruntime took 13 ms of an
episode's 90 for it (some 25 nodes a call, each with its own dispatch, the weights evicted
by the physics between calls), and the loop around it returned to Python every control
step. The network itself is small (the normaliser, a tanh MLP, the residual action head),
so the compiled step computes it, in float32 as onnxruntime does, and runs the whole closed
loop without returning (docs/DESIGN.md "Physics cost").

onnxruntime stays the runtime of record: ``compile_graph`` reads a graph only if it is the
exporter's pattern, node by node, and every network it reads is checked against
onnxruntime on probe observations when it loads (``PARITY_RAD_S``); any other graph (a
composition's ``If`` nodes, a distillation teacher) runs in onnxruntime.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .env import _KERNEL, _LAYOUT
from .errors import InvalidInputError

# The largest difference allowed between the compiled network and onnxruntime, rad/s: the
# two sum float32 products in different orders (measured: about 1e-6).
PARITY_RAD_S = 1e-4
PROBES = 64  # observations of the load-time check


@dataclass(frozen=True)
class NetGraph:
    """What the exporter's graph computes, read from it: clip((x - mean) / std, clip) through
    ``layers`` (weight [out, in], bias [out]; tanh between them), then the head
    clip(ref[clip(round(x[phase_index] * phase_scale), steps)] + scale * u, bound)."""

    mean: np.ndarray
    std: np.ndarray
    clip: tuple[float, float]
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    phase_index: int
    phase_scale: float
    steps: tuple[float, float]
    ref: np.ndarray
    scale: float
    bound: tuple[float, float]


class PolicyNet:
    """A NetGraph laid out for the compiled step: float32 arrays and the int64 net plan that
    _step.c reads (its N_* layout). Read-only once built, so threads share it."""

    __slots__ = ("_addr", "_keep", "in_size", "out_size")

    def __init__(self, g: NetGraph) -> None:
        lay = _LAYOUT
        if not 1 <= len(g.layers) <= lay["net_max_layers"]:
            raise InvalidInputError(
                f"a policy network has 1 to {lay['net_max_layers']} layers, got {len(g.layers)}"
            )
        width = max(max(w.shape) for w, _ in g.layers)
        if width > lay["net_max_width"]:
            raise InvalidInputError(f"a policy network is at most {lay['net_max_width']} wide, got {width}")
        f32 = np.float32
        mean = np.ascontiguousarray(g.mean, dtype=f32)
        std = np.ascontiguousarray(g.std, dtype=f32)
        ref = np.ascontiguousarray(g.ref, dtype=f32)
        reals = np.zeros(lay["net_reals_size"], dtype=f32)
        for key, value in (
            ("clip_lo", g.clip[0]), ("clip_hi", g.clip[1]), ("phase_index", g.phase_index),
            ("phase_scale", g.phase_scale), ("step_lo", g.steps[0]), ("step_hi", g.steps[1]),
            ("scale", g.scale), ("bound_lo", g.bound[0]), ("bound_hi", g.bound[1]),
        ):  # fmt: skip
            reals[lay[f"net_{key}"]] = value
        if ref.ndim != 2 or ref.shape[0] < 1 or std.shape != mean.shape or mean.ndim != 1:
            raise InvalidInputError(
                f"policy network: a reference table [steps, out] and mean and std of one size, "
                f"got {ref.shape}, {mean.shape} and {std.shape}"
            )
        plan = np.zeros(lay["net_size"], dtype=np.int64)
        self.in_size, self.out_size = int(mean.size), int(ref.shape[1])
        keep: list[Any] = [plan, mean, std, ref, reals]
        for key, value in (
            ("in", self.in_size), ("out", self.out_size), ("layers", len(g.layers)),
            ("mean", mean.ctypes.data), ("std", std.ctypes.data), ("reals", reals.ctypes.data),
            ("ref", ref.ctypes.data), ("ref_rows", ref.shape[0]),
        ):  # fmt: skip
            plan[lay[f"net_{key}"]] = value
        fan_in = self.in_size
        for i, (w, b) in enumerate(g.layers):
            wt = np.ascontiguousarray(np.asarray(w, dtype=f32).T)  # [in, out]: net_forward's order
            bias = np.ascontiguousarray(b, dtype=f32)
            if wt.shape[0] != fan_in or bias.shape != (wt.shape[1],):
                raise InvalidInputError(f"policy network layer {i}: weight {w.shape} after {fan_in} inputs")
            at = lay["net_layer0"] + lay["net_layer_size"] * i
            plan[at + lay["net_layer_w"]] = wt.ctypes.data
            plan[at + lay["net_layer_b"]] = bias.ctypes.data
            plan[at + lay["net_layer_in"]] = wt.shape[0]
            plan[at + lay["net_layer_out"]] = wt.shape[1]
            keep += [wt, bias]
            fan_in = wt.shape[1]
        if fan_in != self.out_size or not 0 <= g.phase_index < self.in_size:
            raise InvalidInputError(
                f"policy network: {fan_in} outputs for a {self.out_size}-wide head, phase index "
                f"{g.phase_index} of {self.in_size} inputs"
            )
        self._keep = tuple(keep)
        self._addr = plan.ctypes.data

    @property
    def address(self) -> int:
        """The net plan's address (for _step.run; valid while this object lives)."""
        return self._addr

    def act(self, obs: np.ndarray) -> np.ndarray:
        """float [B, in] (or [in]) -> float64 [B, out] (or [out]) rad/s."""
        x = np.ascontiguousarray(obs, dtype=np.float64)
        flat = x.ndim == 1
        x = x[None] if flat else x
        if x.ndim != 2 or x.shape[1] != self.in_size:
            raise InvalidInputError(
                f"the policy network takes [B, {self.in_size}] observations, got {obs.shape}"
            )
        out = np.empty((x.shape[0], self.out_size))
        _KERNEL.net_act(self._addr, x.ctypes.data, out.ctypes.data, x.shape[0])
        return out[0] if flat else out


def compile_graph(model: Any, input_name: str, output_name: str) -> NetGraph | None:
    """The NetGraph of an onnx ModelProto if it is the exporter's graph, node for node;
    None for any other graph (it runs in onnxruntime)."""
    from onnx import numpy_helper

    graph = model.graph
    values: dict[str, np.ndarray] = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    nodes = []
    for node in graph.node:
        if node.op_type == "Constant" and len(node.attribute) == 1 and node.attribute[0].name == "value":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
        else:
            nodes.append(node)
    try:
        return _read(nodes, values, input_name, output_name)
    except (_NotTheExport, IndexError, KeyError, ValueError, TypeError):
        return None


class _NotTheExport(Exception):
    pass


def _read(nodes: Sequence[Any], values: dict[str, np.ndarray], x: str, y: str) -> NetGraph:
    it = iter(nodes)

    def take(op: str, data: str, consts: int = 1) -> tuple[Any, list[np.ndarray]]:
        """The next node: ``op`` on ``data`` (its first input, or either for Mul and Add) and
        ``consts`` constant inputs, in their order."""
        node = next(it, None)
        if node is None or node.op_type != op or data not in node.input:
            raise _NotTheExport
        if node.input[0] != data and op not in ("Mul", "Add"):
            raise _NotTheExport
        others = [name for name in node.input if name != data]
        found = [values[name] for name in others if name in values]
        if len(found) != consts or len(node.output) != 1:
            raise _NotTheExport
        return node, found

    def scalar(a: np.ndarray) -> float:
        if a.size != 1:
            raise _NotTheExport
        return float(a.reshape(()))

    sub, (mean,) = take("Sub", x)
    div, (std,) = take("Div", sub.output[0])
    clip, (lo, hi) = take("Clip", div.output[0], 2)
    h = clip.output[0]
    layers = []
    while True:
        gemm, (w, b) = take("Gemm", h, 2)
        attrs = {a.name: a for a in gemm.attribute}
        if (
            attrs.get("transB") is None
            or attrs["transB"].i != 1
            or ("transA" in attrs and attrs["transA"].i != 0)
            or ("alpha" in attrs and attrs["alpha"].f != 1.0)
            or ("beta" in attrs and attrs["beta"].f != 1.0)
        ):
            raise _NotTheExport
        layers.append((w, b))
        h = gemm.output[0]
        node = next(it, None)
        if node is None:
            raise _NotTheExport
        if node.op_type != "Tanh":
            break
        if list(node.input) != [h]:
            raise _NotTheExport
        h = node.output[0]
    u = h
    # the head: node is the Gather of the phase from the raw observation
    if node.op_type != "Gather" or node.input[0] != x or node.input[1] not in values:
        raise _NotTheExport
    phase_index = values[node.input[1]]
    axis = {a.name: a.i for a in node.attribute}.get("axis", 0)
    if axis != 1 or phase_index.ndim != 0:
        raise _NotTheExport
    mul, (phase_scale,) = take("Mul", node.output[0])
    rnd, _ = take("Round", mul.output[0], 0)
    sclip, (slo, shi) = take("Clip", rnd.output[0], 2)
    cast, _ = take("Cast", sclip.output[0], 0)
    gather = next(it, None)
    if gather is None or gather.op_type != "Gather" or list(gather.input)[1:] != [cast.output[0]]:
        raise _NotTheExport
    ref = values[gather.input[0]]
    if {a.name: a.i for a in gather.attribute}.get("axis", 0) != 0 or ref.ndim != 2:
        raise _NotTheExport
    smul, (scale,) = take("Mul", u)
    add, _ = take("Add", smul.output[0], 0)
    if gather.output[0] not in add.input:
        raise _NotTheExport
    out, (blo, bhi) = take("Clip", add.output[0], 2)
    if out.output[0] != y or next(it, None) is not None:
        raise _NotTheExport
    return NetGraph(
        mean=mean,
        std=std,
        clip=(scalar(lo), scalar(hi)),
        layers=tuple(layers),
        phase_index=int(phase_index),
        phase_scale=scalar(phase_scale),
        steps=(scalar(slo), scalar(shi)),
        ref=ref,
        scale=scalar(scale),
        bound=(scalar(blo), scalar(bhi)),
    )


def probes(g: NetGraph) -> np.ndarray:
    """The load-time check's observations (float32 [PROBES, in]): drawn around the
    normaliser's statistics (some past its clip), the phase swept over [0, 1]."""
    rng = np.random.default_rng(0)
    mean, std = g.mean.astype(np.float64), g.std.astype(np.float64)
    x = mean + std * rng.normal(0.0, 2.0, size=(PROBES, mean.size))
    x[:, g.phase_index] = np.linspace(0.0, 1.0, PROBES)
    return x.astype(np.float32)
