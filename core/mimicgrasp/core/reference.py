"""Reference grasp clips (METHOD section 3) and their open file format.

File format "mimicgrasp-reference" version 1 (JSON, documented in docs/REFERENCE_FORMAT.md):
``fps``, ``units`` ("rad"), ``dof_names`` (the 20 DoFs, any order), ``frames`` (n x 20),
and ``phases``, the episode's timeline as fractions of its duration.

The shipped default, ``data/power_grasp.json``, is written by ``power_grasp_reference()``
(``python -m mimicgrasp.core.reference --write``); a test keeps the two identical.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import CONTROL_DT_S
from .errors import ReferenceFormatError
from .joints import DOF_NAMES, DOF_REST, N_DOFS, clamp_to_limits

FORMAT_NAME = "mimicgrasp-reference"
FORMAT_VERSION = 1
DEFAULT_REFERENCE_PATH = Path(__file__).parent / "data" / "power_grasp.json"
MAX_FRAMES = 20_000
MAX_DURATION_S = 20.0


@dataclass(frozen=True)
class Timeline:
    """Phase markers, fractions of the episode (0 = start, 1 = end), in increasing order.

    approach_end: the wrist reaches its grasp pose. close_start / close_end: the fingers
    close. lift_start / lift_end: the wrist lifts; then it holds the object in the air.
    """

    approach_end: float = 0.8 / 3.6
    close_start: float = 0.8 / 3.6
    close_end: float = 1.5 / 3.6
    lift_start: float = 2.0 / 3.6
    lift_end: float = 2.6 / 3.6

    def __post_init__(self) -> None:
        marks = [self.approach_end, self.close_start, self.close_end, self.lift_start, self.lift_end]
        ok = all(math.isfinite(v) and 0.0 < v < 1.0 for v in marks)
        if not ok or self.close_start >= self.close_end or self.close_end > self.lift_start:
            raise ReferenceFormatError(
                "phases must be fractions in (0, 1) with close_start < close_end <= lift_start "
                f"< lift_end, got {marks}"
            )
        if self.approach_end > self.lift_start or self.lift_start >= self.lift_end:
            raise ReferenceFormatError(f"phases need approach_end <= lift_start < lift_end, got {marks}")


@dataclass(frozen=True)
class Reference:
    """A reference clip resampled to the control rate.

    ``dof``: float64 [n + 1, 20], rad, frame k at time k * CONTROL_DT_S. An episode of this
    reference has n control steps.
    """

    name: str
    dof: np.ndarray
    timeline: Timeline = field(default_factory=Timeline)

    @property
    def n_steps(self) -> int:
        return int(self.dof.shape[0]) - 1

    @property
    def duration(self) -> float:
        return self.n_steps * CONTROL_DT_S

    @functools.cached_property
    def velocity(self) -> np.ndarray:
        """float64 [n + 1, 20], rad/s: forward differences (the last repeats the one before)."""
        v = np.diff(self.dof, axis=0) / CONTROL_DT_S
        return np.vstack([v, v[-1:]])


def min_jerk(u: float) -> float:
    """Flash & Hogan 1985 minimum-jerk profile, 0 at u <= 0 and 1 at u >= 1."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


def resample(frames: np.ndarray, fps: float) -> np.ndarray:
    """Linear resampling of float [m, 20] frames at ``fps`` to the control rate."""
    duration = (frames.shape[0] - 1) / fps
    n = max(1, round(duration / CONTROL_DT_S))
    src_t = np.arange(frames.shape[0]) / fps
    dst_t = np.minimum(np.arange(n + 1) * CONTROL_DT_S, src_t[-1])
    return np.column_stack([np.interp(dst_t, src_t, frames[:, i]) for i in range(N_DOFS)])


def from_frames(name: str, frames: np.ndarray, fps: float, timeline: Timeline | None = None) -> Reference:
    """A reference from float [m, 20] rad frames at ``fps`` (e.g. a BVH import)."""
    if not (math.isfinite(fps) and 1.0 <= fps <= 1000.0):
        raise ReferenceFormatError(f"fps must be a number in [1, 1000], got {fps!r}")
    if frames.ndim != 2 or frames.shape[1] != N_DOFS or frames.shape[0] < 2:
        raise ReferenceFormatError(f"frames must be m x {N_DOFS} with m >= 2, got shape {frames.shape}")
    if frames.shape[0] > MAX_FRAMES or (frames.shape[0] - 1) / fps > MAX_DURATION_S:
        raise ReferenceFormatError(
            f"a clip may hold at most {MAX_FRAMES} frames and {MAX_DURATION_S} s, "
            f"got {frames.shape[0]} frames at {fps} fps"
        )
    if not np.all(np.isfinite(frames)):
        raise ReferenceFormatError("frames must be finite numbers, got NaN or infinity")
    dof, _ = clamp_to_limits(resample(frames.astype(np.float64), fps), f"reference {name!r}")
    return Reference(name=name, dof=dof, timeline=timeline or Timeline())


def load_reference(path: str | os.PathLike[str] = DEFAULT_REFERENCE_PATH) -> Reference:
    """Read a "mimicgrasp-reference" JSON file."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReferenceFormatError(f"cannot read reference file {os.fspath(path)!r}: {exc}") from exc
    return parse_reference(doc, source=os.fspath(path))


def parse_reference(doc: Any, source: str = "reference") -> Reference:
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise ReferenceFormatError(f"{source}: expected a JSON object with format {FORMAT_NAME!r}")
    if doc.get("version") != FORMAT_VERSION:
        raise ReferenceFormatError(f"{source}: expected version {FORMAT_VERSION}, got {doc.get('version')!r}")
    if doc.get("units") != "rad":
        raise ReferenceFormatError(f"{source}: expected units 'rad', got {doc.get('units')!r}")
    names = doc.get("dof_names")
    if not isinstance(names, list) or sorted(map(str, names)) != sorted(DOF_NAMES) or len(names) != N_DOFS:
        raise ReferenceFormatError(
            f"{source}: dof_names must list the {N_DOFS} DoFs {list(DOF_NAMES)}, got {names!r}"
        )
    try:
        frames = np.asarray(doc["frames"], dtype=np.float64)
        fps = float(doc["fps"])
        timeline = Timeline(**{k: float(v) for k, v in doc.get("phases", {}).items()})
    except (KeyError, TypeError, ValueError) as exc:
        raise ReferenceFormatError(f"{source}: malformed field: {exc}") from exc
    if frames.ndim != 2 or frames.shape[1] != N_DOFS:
        raise ReferenceFormatError(
            f"{source}: frames must be rows of {N_DOFS} numbers, got shape {frames.shape}"
        )
    order = [names.index(n) for n in DOF_NAMES]
    return from_frames(str(doc.get("name", source)), frames[:, order], fps, timeline)


def reference_document(ref: Reference, description: str) -> dict[str, Any]:
    tl = ref.timeline
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "name": ref.name,
        "description": description,
        "fps": round(1.0 / CONTROL_DT_S, 9),
        "units": "rad",
        "dof_names": list(DOF_NAMES),
        "phases": {
            k: getattr(tl, k) for k in ("approach_end", "close_start", "close_end", "lift_start", "lift_end")
        },
        "frames": [[round(float(v), 6) for v in row] for row in ref.dof],
    }


# ---- the default power grasp -------------------------------------------------------------
# Degrees per finger: (MCP abd, MCP flex, PIP flex, DIP flex); thumb: (CMC abd, CMC flex,
# MCP flex, IP flex). Sources and reasoning: docs/REFERENCE_FORMAT.md "The default clip".
PRESHAPE_DEG: dict[str, tuple[float, ...]] = {
    "thumb": (-15.0, -45.0, 10.0, 5.0),
    "index": (-10.0, -5.0, 5.0, 3.0),
    "middle": (-2.0, -5.0, 5.0, 3.0),
    "ring": (6.0, -5.0, 5.0, 3.0),
    "little": (14.0, -5.0, 5.0, 3.0),
}
CLOSED_DEG: dict[str, tuple[float, ...]] = {
    "thumb": (-30.0, -20.0, 70.0, 56.0),
    "index": (-6.0, 39.0, 48.0, 32.0),
    "middle": (0.0, 22.0, 64.0, 42.0),
    "ring": (5.0, 26.0, 54.0, 36.0),
    "little": (10.0, 44.0, 19.0, 13.0),
}
# (time s, pose): rest, pre-shape during the approach, closing, hold through the lift.
_KEYS: tuple[tuple[float, str], ...] = (
    (0.0, "rest"),
    (0.15, "rest"),
    (0.7, "preshape"),
    (0.8, "preshape"),
    (1.5, "closed"),
    (3.6, "closed"),
)


def _pose(table: dict[str, tuple[float, ...]] | None) -> np.ndarray:
    if table is None:
        return np.array(DOF_REST)
    return np.radians(np.concatenate([table[f] for f in ("thumb", "index", "middle", "ring", "little")]))


def power_grasp_reference() -> Reference:
    """The shipped transverse power grasp, sampled at the control rate with minimum-jerk
    transitions between the key poses (Flash & Hogan 1985)."""
    poses = {"rest": _pose(None), "preshape": _pose(PRESHAPE_DEG), "closed": _pose(CLOSED_DEG)}
    n = round(_KEYS[-1][0] / CONTROL_DT_S)
    out = np.zeros((n + 1, N_DOFS))
    for k in range(n + 1):
        t = k * CONTROL_DT_S
        for (t0, p0), (t1, p1) in itertools.pairwise(_KEYS):
            if t0 <= t <= t1 + 1e-12:
                u = (t - t0) / (t1 - t0)
                out[k] = poses[p0] + min_jerk(u) * (poses[p1] - poses[p0])
                break
    return Reference(name="power_grasp", dof=np.round(out, 6))


def load_bvh_reference(path: str | os.PathLike[str], timeline: Timeline | None = None) -> Reference:
    """A reference from a Mixamo-named BVH clip (see bvh.py), resampled to the control rate.
    The clip carries no phases: the default timeline applies unless one is given."""
    from .bvh import load_bvh  # the BVH parser is only needed for imports

    clip = load_bvh(path)
    return from_frames(Path(path).stem, clip.dof, clip.fps, timeline)


@functools.lru_cache(maxsize=1)
def load_default_reference() -> Reference:
    return load_reference(DEFAULT_REFERENCE_PATH)


if __name__ == "__main__":
    import sys

    if sys.argv[1:] == ["--write"]:
        doc = reference_document(
            power_grasp_reference(), "Transverse power grasp, designed for a lambda = 0.75 sphere."
        )
        DEFAULT_REFERENCE_PATH.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {DEFAULT_REFERENCE_PATH}")
