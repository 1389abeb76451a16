"""Rotation conventions: rot6d = first two rows, w-first quaternions."""

from __future__ import annotations

import numpy as np
import pytest

from rise_serve.protocol.rotation import (
    matrix_to_quaternion,
    matrix_to_rot6d,
    orthonormalize,
    quaternion_to_matrix,
    rot6d_to_matrix,
    rotation_angle,
)


def random_rotations(n, seed=0):
    q = np.random.default_rng(seed).standard_normal((n, 4))
    return quaternion_to_matrix(q)


def test_ready_pose_from_the_official_agent():
    # eval_agent.py: ready pose quaternion (0, 1, 0) about y = 180 degrees has rot6d [-1,0,0, 0,1,0].
    matrix = quaternion_to_matrix(np.array([0.0, 0.0, 1.0, 0.0]))
    assert np.allclose(matrix_to_rot6d(matrix), [-1, 0, 0, 0, 1, 0])


def test_rows_not_columns():
    # 90 degrees about z: rows are (0,-1,0), (1,0,0), (0,0,1).
    matrix = quaternion_to_matrix(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    assert np.allclose(matrix[0], [0, -1, 0]) and np.allclose(matrix[1], [1, 0, 0])
    assert np.allclose(matrix_to_rot6d(matrix), [0, -1, 0, 1, 0, 0])


def test_roundtrips():
    rotations = random_rotations(200)
    assert np.allclose(rot6d_to_matrix(matrix_to_rot6d(rotations)), rotations, atol=1e-12)
    quats = matrix_to_quaternion(rotations)
    assert (quats[:, 0] >= 0).all()
    assert np.allclose(quaternion_to_matrix(quats), rotations, atol=1e-12)


def test_quaternion_near_180_degrees_is_stable():
    for axis in np.eye(3):
        q = np.concatenate([[1e-9], axis])
        assert np.allclose(quaternion_to_matrix(matrix_to_quaternion(quaternion_to_matrix(q))), quaternion_to_matrix(q))


def test_gram_schmidt_repairs_a_perturbed_6d():
    rotations = random_rotations(50, seed=1)
    noisy = matrix_to_rot6d(rotations) + np.random.default_rng(2).normal(0, 0.01, (50, 6))
    repaired = rot6d_to_matrix(noisy)
    assert np.allclose(repaired @ np.swapaxes(repaired, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(repaired), 1.0)
    assert (rotation_angle(repaired, rotations) < 0.05).all()


def test_orthonormalize_gives_a_rotation():
    m = random_rotations(10, seed=3) + np.random.default_rng(4).normal(0, 0.05, (10, 3, 3))
    r = orthonormalize(m)
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)


def test_zero_vector_is_refused():
    with pytest.raises(ValueError):
        rot6d_to_matrix(np.zeros(6))
