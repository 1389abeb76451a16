"""Rigid-body values for the simulated tabletop: oriented boxes and camera placement (base frame, metres)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Colour = tuple[float, float, float]


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(rotation: np.ndarray) -> float:
    """Heading of a rotation's x axis in the base xy plane (radians)."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def wrap_quarter_turn(angle: float) -> float:
    """An angle modulo 90 degrees, in [-45, 45) degrees: a cube looks the same every quarter turn."""
    quarter = np.pi / 2
    return float((angle + quarter / 2) % quarter - quarter / 2)


@dataclass(frozen=True)
class Box:
    """An oriented box: centre [3], rotation [3, 3] (columns are the box axes), half extents [3]."""

    centre: np.ndarray
    rotation: np.ndarray
    half: np.ndarray
    colour: Colour
    name: str = ""

    def corners(self) -> np.ndarray:
        """The 8 corners [8, 3]."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        return self.centre + (signs * self.half) @ self.rotation.T

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        local = (np.asarray(points) - self.centre) @ self.rotation
        return np.all(np.abs(local) <= self.half + margin, axis=-1)


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """base_from_camera (4x4) for a camera at `eye` looking at `target`.

    The camera frame is the optical one RealSense and the official pipeline use: x right,
    y down, z forward.
    """
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("the camera looks straight along `up`; choose another up vector")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([right, down, forward])
    pose[:3, 3] = eye
    return pose
