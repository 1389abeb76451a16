"""Rotation conversions in numpy, with the official RISE conventions.

rot6d is the first two *rows* of the rotation matrix, flattened row-major (pytorch3d's
`matrix_to_rotation_6d`); decoding is Gram-Schmidt on those rows. Quaternions are
w-first (w, x, y, z) with w >= 0. All functions accept leading batch dimensions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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


def quaternion_from_rows(rows: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    """One rotation matrix given as three rows of floats -> (w, x, y, z), w >= 0, in plain floats.

    Scalar arithmetic: a control loop converts single matrices, where array overhead dominates.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = rows
    trace = m00 + m11 + m22
    if trace >= max(m00, m11, m22):
        r = (1.0 + trace) ** 0.5
        q = (r / 2, (m21 - m12) / (2 * r), (m02 - m20) / (2 * r), (m10 - m01) / (2 * r))
    elif m00 >= m11 and m00 >= m22:
        r = (1.0 + m00 - m11 - m22) ** 0.5
        q = ((m21 - m12) / (2 * r), r / 2, (m01 + m10) / (2 * r), (m02 + m20) / (2 * r))
    elif m11 >= m22:
        r = (1.0 - m00 + m11 - m22) ** 0.5
        q = ((m02 - m20) / (2 * r), (m01 + m10) / (2 * r), r / 2, (m12 + m21) / (2 * r))
    else:
        r = (1.0 - m00 - m11 + m22) ** 0.5
        q = ((m10 - m01) / (2 * r), (m02 + m20) / (2 * r), (m12 + m21) / (2 * r), r / 2)
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = -1.0 if q[0] < 0 else 1.0
    return (sign * q[0] / norm, sign * q[1] / norm, sign * q[2] / norm, sign * q[3] / norm)


def matrix_to_quaternion(matrix: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 4] (w, x, y, z), w >= 0, choosing the best-conditioned formula."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape == (3, 3):
        return np.array(quaternion_from_rows(m.tolist()))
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
    if q.shape == (4,):
        w, x, y, z = q.tolist()
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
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


def slerp(a: np.ndarray, b: np.ndarray, fraction: float) -> np.ndarray:
    """The rotation `fraction` of the way from matrix a to matrix b along the shortest arc."""
    return quaternion_to_matrix(quaternion_slerp(matrix_to_quaternion(a), matrix_to_quaternion(b), fraction))


def quaternion_slerp(qa: np.ndarray, qb: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (w-first), shortest arc."""
    dot = float(np.dot(qa, qb))
    if dot < 0:  # q and -q are the same rotation: take the short way round
        qb, dot = -qb, -dot
    if dot > 0.9995:  # nearly identical: linear interpolation is exact enough and stable
        q = qa + fraction * (qb - qa)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - fraction) * theta) * qa + np.sin(fraction * theta) * qb) / np.sin(theta)
    return q / np.linalg.norm(q)
