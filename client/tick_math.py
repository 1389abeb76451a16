"""Vector and rotation arithmetic for one control tick, in plain floats.

A tick handles a few 3-vectors and 3x3 matrices. At that size numpy's per-call overhead is most
of the cost, and a 10 Hz loop idles ~99 % of the time, so every tick runs from cold caches: on
the development VM a small numpy workload ran 8x slower after a 100 ms sleep than back to back,
the same arithmetic on floats 3x slower (bench/client_step.py). Whole chunks (arrival, frame
changes) stay in numpy, in the request thread; what runs on the control thread is here.

Rotations are row tuples ((r00, r01, r02), ...); quaternions (w, x, y, z) with the conventions of
protocol/rotation.py, whose numpy functions these match (tests/test_tick_math.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..protocol.rotation import orthonormalize, quaternion_from_rows

Vec3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]
Rows = tuple[Vec3, Vec3, Vec3]

# Newton's polar iteration converges quadratically from a near-rotation; a weighted mean of
# rotations a tick apart needs 3-4 steps. Anything slower is handed to the SVD.
_POLAR_STEPS = 12
_POLAR_TOLERANCE = 1e-14
_MIN_DETERMINANT = 0.1


def vec3(values: Sequence[float]) -> Vec3:
    a, b, c = values
    return (float(a), float(b), float(c))


def rows(matrix: Sequence[Sequence[float]]) -> Rows:
    a, b, c = matrix
    return (vec3(a), vec3(b), vec3(c))


def all_finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def norm(v: Sequence[float]) -> float:
    return math.sqrt(sum(x * x for x in v))


def lerp(a: Sequence[float], b: Sequence[float], fraction: float) -> tuple[float, ...]:
    keep = 1.0 - fraction
    return tuple(keep * x + fraction * y for x, y in zip(a, b, strict=True))


def weighted_sum(weights: Sequence[float], vectors: Sequence[Sequence[float]]) -> tuple[float, ...]:
    columns = zip(*vectors, strict=True)
    return tuple(sum(w * x for w, x in zip(weights, column, strict=True)) for column in columns)


def quaternion_slerp(qa: Quaternion, qb: Quaternion, fraction: float) -> Quaternion:
    """Shortest-arc spherical interpolation of unit quaternions (protocol.rotation.quaternion_slerp)."""
    dot = qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3]
    if dot < 0:  # q and -q are the same rotation: take the short way round
        qb, dot = (-qb[0], -qb[1], -qb[2], -qb[3]), -dot
    if dot > 0.9995:  # nearly identical: linear interpolation is exact enough and stable
        q = lerp(qa, qb, fraction)
    else:
        theta = math.acos(dot)
        sa, sb, s = math.sin((1 - fraction) * theta), math.sin(fraction * theta), math.sin(theta)
        q = tuple((sa * x + sb * y) / s for x, y in zip(qa, qb, strict=True))
    n = norm(q)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quaternion_to_rows(q: Quaternion) -> Rows:
    n = norm(q)
    if n < 1e-12:
        raise ValueError("cannot make a rotation from a (near) zero quaternion")
    w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def rotation_angle(a: Rows, b: Rows) -> float:
    """Geodesic angle between two rotations: trace(a^T b) = sum of the elementwise products."""
    trace = sum(x * y for ra, rb in zip(a, b, strict=True) for x, y in zip(ra, rb, strict=True))
    return math.acos(min(1.0, max(-1.0, (trace - 1) / 2)))


def slerp(a: Rows, b: Rows, fraction: float) -> Rows:
    """The rotation `fraction` of the way from a to b along the shortest arc."""
    return quaternion_to_rows(quaternion_slerp(quaternion_from_rows(a), quaternion_from_rows(b), fraction))


def _determinant(m: Rows) -> float:
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _inverse_transpose(m: Rows, det: float) -> Rows:
    (a, b, c), (d, e, f), (g, h, i) = m
    return (
        ((e * i - f * h) / det, (f * g - d * i) / det, (d * h - e * g) / det),
        ((c * h - b * i) / det, (a * i - c * g) / det, (b * g - a * h) / det),
        ((b * f - c * e) / det, (c * d - a * f) / det, (a * e - b * d) / det),
    )


def nearest_rotation(m: Rows) -> Rows:
    """The rotation closest to m (Frobenius), as protocol.rotation.orthonormalize (SVD) gives it.

    For det(m) > 0 the orthogonal polar factor is that rotation; Newton's iteration
    X <- (X + X^-T) / 2 reaches it in a few steps from a mean of nearby rotations. A mean of
    rotations far apart (near-singular or reflected) goes to the SVD, which also fixes the sign.
    """
    x = m
    for _ in range(_POLAR_STEPS):
        det = _determinant(x)
        if det < _MIN_DETERMINANT:
            break
        inv_t = _inverse_transpose(x, det)
        nxt = tuple(tuple(0.5 * (p + q) for p, q in zip(rx, ri, strict=True)) for rx, ri in zip(x, inv_t, strict=True))
        change = sum((p - q) ** 2 for rn, rx in zip(nxt, x, strict=True) for p, q in zip(rn, rx, strict=True))
        x = nxt  # type: ignore[assignment]
        if change < _POLAR_TOLERANCE**2:
            return x
    return rows(orthonormalize(np.array(m)).tolist())


def mean_rotation(rotations: Sequence[Rows], weights: Sequence[float]) -> Rows:
    """Weighted mean of rotation matrices projected back onto SO(3) (not a rot6d average)."""
    mean = tuple(
        tuple(sum(w * r[i][j] for w, r in zip(weights, rotations, strict=True)) for j in range(3)) for i in range(3)
    )
    return nearest_rotation(mean)  # type: ignore[arg-type]
