"""The shipped reference clip and its file format."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mimicgrasp.core import reference as ref_mod
from mimicgrasp.core.baselines import ReplayPolicy
from mimicgrasp.core.config import CONTROL_DT_S
from mimicgrasp.core.errors import ReferenceFormatError
from mimicgrasp.core.joints import DOF_LOWER, DOF_NAMES, DOF_UPPER
from mimicgrasp.core.objects import ObjectSpec
from mimicgrasp.core.rollout import rollout

from .conftest import HANDS, SCALES, hand_of


def test_shipped_file_is_what_the_generator_writes() -> None:
    shipped = ref_mod.load_default_reference()
    generated = ref_mod.power_grasp_reference()
    assert np.allclose(shipped.dof, generated.dof, atol=1e-6)
    assert shipped.timeline == generated.timeline


def test_shipped_clip_is_within_limits_and_smooth() -> None:
    ref = ref_mod.load_default_reference()
    assert np.all(ref.dof >= np.array(DOF_LOWER) - 1e-9) and np.all(ref.dof <= np.array(DOF_UPPER) + 1e-9)
    assert ref.duration == pytest.approx(3.6)
    # Human finger speeds stay well under the action bound; minimum jerk has no jumps.
    assert np.max(np.abs(ref.velocity)) < 4.0
    accel = np.diff(ref.velocity, axis=0) / CONTROL_DT_S
    assert np.max(np.abs(accel)) < 40.0


@pytest.mark.parametrize("shape", ["sphere", "cube", "cylinder"])
@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("hand", HANDS)
def test_replay_without_an_object_scores_sim_100(shape: str, scale: float, hand: str) -> None:
    res = rollout(ReplayPolicy(), ObjectSpec(shape, scale, solid=False), hand_of(hand))
    assert res.metrics.sim == 1.0


def _doc() -> dict[str, object]:
    return json.loads(ref_mod.DEFAULT_REFERENCE_PATH.read_text())  # type: ignore[no-any-return]


def test_round_trip_and_reordered_columns(tmp_path: Path) -> None:
    doc = _doc()
    order = list(reversed(range(len(DOF_NAMES))))
    doc["dof_names"] = [DOF_NAMES[i] for i in order]
    doc["frames"] = [[row[i] for i in order] for row in doc["frames"]]  # type: ignore[attr-defined]
    path = tmp_path / "clip.json"
    path.write_text(json.dumps(doc))
    assert np.allclose(ref_mod.load_reference(path).dof, ref_mod.load_default_reference().dof)


def test_other_frame_rates_are_resampled(tmp_path: Path) -> None:
    doc = _doc()
    frames = np.array(doc["frames"])
    doc["frames"] = frames[::2].tolist()  # 25 fps
    doc["fps"] = 25
    path = tmp_path / "clip.json"
    path.write_text(json.dumps(doc))
    ref = ref_mod.load_reference(path)
    assert ref.n_steps == 180
    assert np.allclose(ref.dof[::2], frames[::2], atol=1e-9)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": "other"}, "format"),
        ({"version": 2}, "version 1"),
        ({"units": "deg"}, "units 'rad'"),
        ({"dof_names": ["a"] * 20}, "dof_names must list"),
        ({"frames": [[0.0] * 19] * 5}, "rows of 20"),
        ({"frames": [[0.0] * 20]}, "m >= 2"),
        ({"fps": "fast"}, "malformed"),
        ({"fps": 0}, "fps must be"),
        ({"phases": {"close_start": 0.5, "close_end": 0.4}}, "phases must be"),
        ({"phases": {"bogus": 0.5}}, "malformed"),
    ],
)
def test_malformed_files_name_the_problem(tmp_path: Path, change: dict[str, object], message: str) -> None:
    doc = _doc()
    doc.update(change)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ReferenceFormatError, match=message):
        ref_mod.load_reference(path)


def test_unreadable_and_non_json_files(tmp_path: Path) -> None:
    with pytest.raises(ReferenceFormatError, match="cannot read"):
        ref_mod.load_reference(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ReferenceFormatError, match="cannot read"):
        ref_mod.load_reference(tmp_path / "x.json")


def test_non_finite_frames_are_refused() -> None:
    frames = np.zeros((5, 20))
    frames[2, 3] = math.inf
    with pytest.raises(ReferenceFormatError, match="finite"):
        ref_mod.from_frames("x", frames, 50.0)


def test_out_of_range_frames_are_clamped_with_a_warning() -> None:
    frames = np.zeros((5, 20))
    frames[:, DOF_NAMES.index("index_dip_flex")] = math.radians(60)  # Table 1: 0..45
    with pytest.warns(UserWarning, match=r"index_dip_flex \(by up to 15.0 deg\)"):
        ref = ref_mod.from_frames("x", frames, 50.0)
    assert ref.dof[:, DOF_NAMES.index("index_dip_flex")].max() == pytest.approx(math.radians(45))
