"""Rotation conversions live in the kernel (`rise_serve.protocol.rotation`); this name keeps
robot code's imports working."""

from ..protocol.rotation import (
    matrix_to_quaternion,
    matrix_to_rot6d,
    orthonormalize,
    pose_to_matrix,
    quaternion_slerp,
    quaternion_to_matrix,
    rot6d_to_matrix,
    rotation_angle,
    slerp,
)

__all__ = [
    "matrix_to_quaternion",
    "matrix_to_rot6d",
    "orthonormalize",
    "pose_to_matrix",
    "quaternion_slerp",
    "quaternion_to_matrix",
    "rot6d_to_matrix",
    "rotation_angle",
    "slerp",
]
