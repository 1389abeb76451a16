"""Rotation conversions in numpy, with the official RISE conventions.

rot6d is the first two *rows* of the rotation matrix, flattened row-major (pytorch3d's
`matrix_to_rotation_6d`); decoding is Gram-Schmidt on those rows. Quaternions are
w-first (w, x, y, z) with w >= 0. All functions accept leading batch dimensions.
"""

from __future__ import annotations

import numpy as np


def _normalize(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("cannot orthonormalise a rotation from a (near) zero vector")
    return v / norm


def rot6d_to_matrix(rot6d: np.ndarray) -> np.ndarray:
    """[..., 6] -> [..., 3, 3]: rows b1, b2, b3 from Gram-Schmidt on the two stored rows."""
    rot6d = np.asarray(rot6d, dtype=np.float64)
    a1, a2 = rot6d[..., :3], rot6d[..., 3:6]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-2)


def matrix_to_rot6d(matrix: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 6]: the first two rows."""
    matrix = np.asarray(matrix, dtype=np.float64)
    return matrix[..., :2, :].reshape(*matrix.shape[:-2], 6)


def orthonormalize(matrix: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD projection; fixes the determinant sign)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, -1] *= d[..., None]
    return u @ vt


def matrix_to_quaternion(matrix: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 4] (w, x, y, z), w >= 0, choosing the best-conditioned formula."""
    m = np.asarray(matrix, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 * q_i^2 for i = w, x, y, z; the largest one gives a stable division.
    squares = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    best = np.argmax(squares, axis=-1)
    root = np.sqrt(np.maximum(np.take_along_axis(squares, best[..., None], -1)[..., 0], 1e-300))
    s = 2.0 * root  # = 4 * q_best
    candidates = np.stack(
        [
            np.stack(
                [
                    root / 2,
                    (m[..., 2, 1] - m[..., 1, 2]) / s,
                    (m[..., 0, 2] - m[..., 2, 0]) / s,
                    (m[..., 1, 0] - m[..., 0, 1]) / s,
                ],
                -1,
            ),
            np.stack(
                [
                    (m[..., 2, 1] - m[..., 1, 2]) / s,
                    root / 2,
                    (m[..., 0, 1] + m[..., 1, 0]) / s,
                    (m[..., 0, 2] + m[..., 2, 0]) / s,
                ],
                -1,
            ),
            np.stack(
                [
                    (m[..., 0, 2] - m[..., 2, 0]) / s,
                    (m[..., 0, 1] + m[..., 1, 0]) / s,
                    root / 2,
                    (m[..., 1, 2] + m[..., 2, 1]) / s,
                ],
                -1,
            ),
            np.stack(
                [
                    (m[..., 1, 0] - m[..., 0, 1]) / s,
                    (m[..., 0, 2] + m[..., 2, 0]) / s,
                    (m[..., 1, 2] + m[..., 2, 1]) / s,
                    root / 2,
                ],
                -1,
            ),
        ],
        axis=-2,
    )
    q = np.take_along_axis(candidates, best[..., None, None], -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """[..., 4] (w, x, y, z) -> [..., 3, 3]; the quaternion is normalised first."""
    q = _normalize(np.asarray(quaternion, dtype=np.float64))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotation_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) between rotation matrices a and b."""
    cos = (np.trace(np.swapaxes(a, -1, -2) @ b, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(cos, -1.0, 1.0))


def pose_to_matrix(xyz: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Translation [..., 3] + rotation [..., 3, 3] -> homogeneous [..., 4, 4]."""
    xyz = np.asarray(xyz, dtype=np.float64)
    out = np.zeros((*xyz.shape[:-1], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = xyz
    out[..., 3, 3] = 1.0
    return out
