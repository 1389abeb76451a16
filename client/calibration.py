"""Camera <-> base calibration lives in the kernel (`rise_serve.protocol.calibration`), so that
server-side tools (rise-view) read the same files; this name keeps robot code's imports working."""

from ..protocol.calibration import (
    DIRECTIONS,
    Calibration,
    CalibrationError,
    check_rigid,
    invert_rigid,
    load_calibration,
    load_official_calibration,
    tcp_pose_matrix,
)

__all__ = [
    "DIRECTIONS",
    "Calibration",
    "CalibrationError",
    "check_rigid",
    "invert_rigid",
    "load_calibration",
    "load_official_calibration",
    "tcp_pose_matrix",
]
