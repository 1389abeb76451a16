"""Camera <-> robot-base calibration and the conversion of camera-frame actions to the base frame.

In the kernel because both sides read calibrations: the robot client converts its actions,
rise-view draws the base frame.

The one number that matters is the rigid transform `base_from_camera` (maps a point in camera
coordinates to base coordinates). Files store either direction, so loading always names it.
The official RISE calibration folder stores the other direction: its matrix maps base into
camera and the official eval applies its inverse (rise-reference §3.4).
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from .rotation import matrix_to_rot6d, quaternion_to_matrix, rot6d_to_matrix

DIRECTIONS = ("camera_to_base", "base_to_camera")

# The official in-hand camera: the TCP's pose in the in-hand camera frame (dataset/constants.py).
OFFICIAL_INHAND_CAMERA_SERIAL = "043322070878"
OFFICIAL_INHAND_CAM_TCP = np.array(
    [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.077], [0.0, 0.0, 1.0, 0.2665], [0.0, 0.0, 0.0, 1.0]]
)


class CalibrationError(ValueError):
    """A calibration file is missing, malformed or not a rigid transform."""


def check_rigid(matrix: np.ndarray, name: str = "transform") -> np.ndarray:
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise CalibrationError(f"{name} must be a finite 4x4 matrix, got shape {matrix.shape}")
    rotation = matrix[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or np.linalg.det(rotation) < 0.999:
        raise CalibrationError(f"{name} is not a rigid transform (its 3x3 block is not a rotation)")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{name}'s last row must be [0, 0, 0, 1]")
    return matrix


def invert_rigid(matrix: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = matrix[:3, :3].T
    out[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return out


@dataclass(frozen=True)
class Calibration:
    """base_from_camera: 4x4, maps camera-frame points to base-frame points."""

    base_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    tcp_offset: np.ndarray = field(default_factory=lambda: np.eye(4))  # applied on the right: tool pose in TCP frame
    source: str = "identity"

    def __post_init__(self) -> None:
        object.__setattr__(self, "base_from_camera", check_rigid(self.base_from_camera, "base_from_camera"))
        object.__setattr__(self, "tcp_offset", check_rigid(self.tcp_offset, "tcp_offset"))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray, direction: str, source: str = "matrix") -> Calibration:
        if direction not in DIRECTIONS:
            raise CalibrationError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        matrix = check_rigid(matrix, source)
        return cls(base_from_camera=matrix if direction == "camera_to_base" else invert_rigid(matrix), source=source)

    def with_tcp_offset(self, offset: np.ndarray) -> Calibration:
        return Calibration(self.base_from_camera, check_rigid(offset, "tcp_offset"), self.source)

    def poses_to_base(self, xyz: np.ndarray, rot6d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame positions [..., 3] and rot6d [..., 6] -> base-frame positions and rotations [..., 3, 3]."""
        rotation_bc, translation_bc = self.base_from_camera[:3, :3], self.base_from_camera[:3, 3]
        rotation = rotation_bc @ rot6d_to_matrix(rot6d)
        position = np.asarray(xyz, dtype=np.float64) @ rotation_bc.T + translation_bc
        if not np.array_equal(self.tcp_offset, np.eye(4)):
            position = position + rotation @ self.tcp_offset[:3, 3]
            rotation = rotation @ self.tcp_offset[:3, :3]
        return position, rotation

    def actions_to_base(self, actions: np.ndarray) -> np.ndarray:
        """[T, 10] camera-frame actions -> [T, 10] base-frame actions (rot6d re-derived from the rotation)."""
        position, rotation = self.poses_to_base(actions[:, :3], actions[:, 3:9])
        return np.concatenate([position, matrix_to_rot6d(rotation), actions[:, 9:10]], axis=1)


# ------------------------------------------------------------------------- loading


def load_calibration(path: str | Path, direction: str | None = None) -> Calibration:
    """A 4x4 from `.npy` (direction required), or JSON/YAML {"matrix": 4x4, "direction": ...}."""
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"calibration {path} not found")
    if path.is_dir():
        raise CalibrationError(f"{path} is a folder: use load_official_calibration() for an official calib folder")
    if path.suffix == ".npy":
        if direction is None:
            raise CalibrationError(f"{path}: a bare matrix does not say its direction; pass one of {DIRECTIONS}")
        return Calibration.from_matrix(np.load(path, allow_pickle=False), direction, source=str(path))
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    if not isinstance(data, dict) or "matrix" not in data:
        raise CalibrationError(f"{path} must hold a mapping with 'matrix' (4x4) and 'direction'")
    file_direction = data.get("direction", direction)
    if file_direction is None:
        raise CalibrationError(f"{path} does not name the direction; add direction: camera_to_base or base_to_camera")
    if direction is not None and direction != file_direction:
        raise CalibrationError(f"{path} says direction {file_direction!r}, the caller expected {direction!r}")
    calibration = Calibration.from_matrix(np.asarray(data["matrix"], dtype=np.float64), file_direction, str(path))
    if "tcp_offset" in data:
        calibration = calibration.with_tcp_offset(np.asarray(data["tcp_offset"], dtype=np.float64))
    return calibration


class _ArraysOnly(pickle.Unpickler):
    """Unpickles numpy arrays inside builtin containers and nothing else (no code execution)."""

    _ALLOWED: ClassVar[frozenset[tuple[str, str]]] = frozenset(
        {
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy", "ndarray"),
            ("numpy", "dtype"),
            ("numpy.core.multiarray", "scalar"),
            ("numpy._core.multiarray", "scalar"),
        }
    )

    def find_class(self, module: str, name: str):
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise CalibrationError(f"refusing to load {module}.{name} from a calibration file")


def load_object_npy(path: Path) -> object:
    """np.load(allow_pickle=True) for the official extrinsics.npy, but restricted to arrays."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        _, _, dtype = read_header(f)
        if dtype.hasobject:
            value = _ArraysOnly(f).load()
            return value.item() if isinstance(value, np.ndarray) and value.shape == () else value
        f.seek(0)
        return np.load(f, allow_pickle=False)


def tcp_pose_matrix(tcp: np.ndarray) -> np.ndarray:
    """[x, y, z, qw, qx, qy, qz] -> 4x4 (the official tcp.npy and Flexiv pose format)."""
    tcp = np.asarray(tcp, dtype=np.float64).reshape(-1)
    if tcp.shape != (7,):
        raise CalibrationError(f"a TCP pose is [x, y, z, qw, qx, qy, qz], got {tcp.shape}")
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(tcp[3:])
    out[:3, 3] = tcp[:3]
    return out


def load_official_calibration(
    folder: str | Path,
    camera_serial: str,
    inhand_serial: str = OFFICIAL_INHAND_CAMERA_SERIAL,
    inhand_cam_tcp: np.ndarray = OFFICIAL_INHAND_CAM_TCP,
) -> Calibration:
    """An official RISE `calib/<timestamp>/` folder (extrinsics.npy + tcp.npy) for one global camera.

    The official Projector composes M = E_cam . E_inhand^-1 . INHAND_CAM_TCP . T_tcp^-1 with
    E_x the marker pose in camera x; M maps base into the camera frame, so base_from_camera = M^-1.
    """
    folder = Path(folder)
    extrinsics_path, tcp_path = folder / "extrinsics.npy", folder / "tcp.npy"
    for path in (extrinsics_path, tcp_path):
        if not path.is_file():
            raise CalibrationError(f"{path} not found: an official calibration folder holds extrinsics.npy and tcp.npy")
    extrinsics = load_object_npy(extrinsics_path)
    if not isinstance(extrinsics, dict):
        raise CalibrationError(f"{extrinsics_path} must hold a dict from camera serial to a 4x4 matrix")
    missing = [s for s in (camera_serial, inhand_serial) if s not in extrinsics]
    if missing:
        raise CalibrationError(f"{extrinsics_path} has no extrinsics for {missing}; it has {sorted(extrinsics)}")
    e_cam = check_rigid(np.asarray(extrinsics[camera_serial]).squeeze(), f"extrinsics[{camera_serial}]")
    e_inhand = check_rigid(np.asarray(extrinsics[inhand_serial]).squeeze(), f"extrinsics[{inhand_serial}]")
    t_tcp = tcp_pose_matrix(np.load(tcp_path, allow_pickle=False))
    base_to_camera = e_cam @ invert_rigid(e_inhand) @ inhand_cam_tcp @ invert_rigid(t_tcp)
    return Calibration.from_matrix(base_to_camera, "base_to_camera", source=f"{folder} ({camera_serial})")
