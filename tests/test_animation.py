"""The animation's quaternion handling against its step-by-step definitions."""

from __future__ import annotations

import numpy as np

from mimicgrasp.core.animation import continuous


def _continuous_one_by_one(q: np.ndarray) -> np.ndarray:
    out = q.copy()
    for k in range(1, out.shape[0]):
        flip = np.sum(out[k] * out[k - 1], axis=-1) < 0
        out[k][flip] *= -1
    return out


def test_vectorised_hemisphere_continuity_is_the_sequential_one() -> None:
    rng = np.random.default_rng(0)
    for shape in [(1, 4), (2, 4), (50, 4), (40, 15, 4)]:
        q = rng.normal(size=shape)
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        out = continuous(q)
        assert np.array_equal(out, _continuous_one_by_one(q))
        assert np.all(np.sum(out[1:] * out[:-1], axis=-1) >= 0)
        assert np.array_equal(np.abs(out), np.abs(q))  # signs only


def test_a_zero_dot_product_keeps_the_sign() -> None:
    q = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0]])
    assert np.array_equal(continuous(q), _continuous_one_by_one(q))
