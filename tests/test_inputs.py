"""Bad input gets a domain error that names the value and the expected range."""

from __future__ import annotations

import math

import pytest

from mimicgrasp.core.errors import InvalidHandError, InvalidObjectError
from mimicgrasp.core.hand import FINGER_SCALE_MAX, FINGER_SCALE_MIN, HandSpec
from mimicgrasp.core.objects import SCALE_MAX, SCALE_MIN, ObjectSpec


@pytest.mark.parametrize("shape", ["torus", "", "Sphere"])
def test_unknown_shape(shape: str) -> None:
    with pytest.raises(InvalidObjectError, match=rf"shape must be one of .*got '{shape}'"):
        ObjectSpec(shape, 0.75)


@pytest.mark.parametrize("scale", [0.0, -1.0, SCALE_MIN - 0.01, SCALE_MAX + 0.01, math.nan, math.inf])
def test_scale_out_of_range(scale: float) -> None:
    with pytest.raises(
        InvalidObjectError, match=rf"scale must be a finite number in \[{SCALE_MIN}, {SCALE_MAX}\]"
    ):
        ObjectSpec("sphere", scale)


@pytest.mark.parametrize("scale", [True, "0.5"])
def test_scale_not_a_number(scale: object) -> None:
    with pytest.raises(InvalidObjectError, match="scale must be a number"):
        ObjectSpec("sphere", scale)  # type: ignore[arg-type]


def test_no_scale_and_no_size_is_the_default_lambda() -> None:
    """None is "not given" (a sized form has no scale): the paper's shapes take 0.75."""
    assert ObjectSpec("sphere", None) == ObjectSpec("sphere", 0.75)


def test_offset_and_yaw_bounds() -> None:
    with pytest.raises(InvalidObjectError, match=r"offset\[1\]"):
        ObjectSpec("cube", 0.5, offset=(0.0, 0.5))
    with pytest.raises(InvalidObjectError, match="yaw"):
        ObjectSpec("cube", 0.5, yaw=4.0)


@pytest.mark.parametrize(
    ("scale", "message"),
    [
        (0.5, r"finger_scale\[thumb\]\[0\] must be a finite number in"),
        (2.0, r"in \[0.6, 1.5\], got 2.0"),
        ([1.0, 1.0, 1.0], "got 3 entries"),
        ([1.0, 1.0, [1.0, 1.0], 1.0, 1.0], r"finger_scale\[middle\] must list 3"),
        ([1.0, 1.0, 1.0, 1.0, math.nan], r"finger_scale\[little\]\[0\] must be a finite"),
        (True, "must be a number"),
        ("1", "must be a number"),
    ],
)
def test_bad_finger_scales(scale: object, message: str) -> None:
    with pytest.raises(InvalidHandError, match=message):
        HandSpec.from_scale(scale)  # type: ignore[arg-type]


def test_finger_scale_forms() -> None:
    assert HandSpec.from_scale(1.2).finger_scale == ((1.2, 1.2, 1.2),) * 5
    per_finger = HandSpec.from_scale([0.7, 0.8, 0.9, 1.0, 1.1])
    assert per_finger.finger_scale[2] == (0.9, 0.9, 0.9)
    per_segment = HandSpec.from_scale([[FINGER_SCALE_MIN, 1.0, FINGER_SCALE_MAX]] * 5)
    assert per_segment.finger_scale[4] == (FINGER_SCALE_MIN, 1.0, FINGER_SCALE_MAX)
