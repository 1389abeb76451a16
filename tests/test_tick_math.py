"""The control tick's float arithmetic (client/tick_math.py) against numpy's (protocol/rotation.py).

The references are independent: the nearest rotation from numpy's SVD, quaternions from the
vectorised (batched) conversion, slerp and angles from the array functions.
"""

from __future__ import annotations

import numpy as np
import pytest

from rise_serve.client import tick_math
from rise_serve.protocol.rotation import (
    matrix_to_quaternion,
    orthonormalize,
    quaternion_slerp,
    quaternion_to_matrix,
    rotation_angle,
    slerp,
)


def random_rotations(rng: np.random.Generator, n: int, spread: float | None = None) -> np.ndarray:
    """n rotations; with spread, within about that many radians of one random rotation."""
    if spread is None:
        return quaternion_to_matrix(rng.standard_normal((n, 4)))
    centre = quaternion_to_matrix(rng.standard_normal(4))
    axes = rng.standard_normal((n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0, spread, n)
    offsets = quaternion_to_matrix(np.concatenate([np.cos(angles / 2)[:, None], np.sin(angles / 2)[:, None] * axes], 1))
    return centre @ offsets


def as_rows(m: np.ndarray) -> tick_math.Rows:
    return tick_math.rows(m.tolist())


@pytest.mark.parametrize("spread", [0.05, 0.6, 2.5, None])
def test_weighted_mean_rotation_equals_the_svd_projection(spread):
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(2, 6))
        rotations = random_rotations(rng, n, spread)
        weights = rng.uniform(0.1, 1.0, n)
        weights /= weights.sum()
        expected = orthonormalize(np.tensordot(weights, rotations, axes=1))
        got = np.array(tick_math.mean_rotation([as_rows(r) for r in rotations], weights.tolist()))
        np.testing.assert_allclose(got, expected, atol=1e-10)
        np.testing.assert_allclose(got @ got.T, np.eye(3), atol=1e-12)


def test_nearest_rotation_of_a_reflection_has_determinant_one_like_the_svd():
    reflection = np.diag([1.0, 1.0, -1.0]) @ random_rotations(np.random.default_rng(1), 1)[0]
    got = np.array(tick_math.nearest_rotation(as_rows(reflection)))
    np.testing.assert_allclose(got, orthonormalize(reflection), atol=1e-12)
    assert np.linalg.det(got) == pytest.approx(1.0)


def test_quaternions_and_matrices_round_trip_as_numpy_does():
    rng = np.random.default_rng(2)
    rotations = random_rotations(rng, 300)
    batched = matrix_to_quaternion(rotations)  # the vectorised formula, not the scalar one
    for rotation, quaternion in zip(rotations, batched, strict=True):
        from_rows = tick_math.quaternion_from_rows(rotation.tolist())
        np.testing.assert_allclose(from_rows, quaternion, atol=1e-12)
        np.testing.assert_allclose(tick_math.quaternion_to_rows(from_rows), rotation, atol=1e-12)


def test_slerp_and_angle_match_numpy():
    rng = np.random.default_rng(3)
    for _ in range(300):
        a, b = random_rotations(rng, 2)
        qa, qb = matrix_to_quaternion(a), matrix_to_quaternion(b)
        fraction = float(rng.uniform())
        np.testing.assert_allclose(
            tick_math.quaternion_slerp(tuple(qa), tuple(qb), fraction), quaternion_slerp(qa, qb, fraction), atol=1e-12
        )
        np.testing.assert_allclose(tick_math.slerp(as_rows(a), as_rows(b), fraction), slerp(a, b, fraction), atol=1e-10)
        assert tick_math.rotation_angle(as_rows(a), as_rows(b)) == pytest.approx(float(rotation_angle(a, b)), abs=1e-9)


def test_vector_helpers():
    assert tick_math.norm((3.0, 4.0, 12.0)) == pytest.approx(13.0)
    assert tick_math.lerp((0.0, 2.0), (1.0, 4.0), 0.25) == pytest.approx((0.25, 2.5))
    assert tick_math.weighted_sum((0.25, 0.75), [(4.0, 0.0), (0.0, 8.0)]) == pytest.approx((1.0, 6.0))
    assert tick_math.all_finite(1.0, -2.0) and not tick_math.all_finite(1.0, float("nan"))
    with pytest.raises(ValueError, match="zero quaternion"):
        tick_math.quaternion_to_rows((0.0, 0.0, 0.0, 0.0))
