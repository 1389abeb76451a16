"""The robot-side half of rise-serve: numpy, msgpack, zenoh and httpx only (no torch).

    from rise_serve.client import RiseClient, ClientConfig, load_calibration

See README.md for a complete control loop.
"""

from ..protocol.calibration import Calibration, load_calibration, load_official_calibration
from ..protocol.frames import RGBD, Intrinsics
from ..protocol.recordings.reader import RecordedFrames
from ..protocol.recordings.realsense import RealSenseCamera, RealSenseConfig
from ..protocol.recordings.writer import FrameRecorder
from .actions import Command, Pose
from .arm import Arm, FlexivArm, SimulatedArm
from .config import ClientConfig
from .ensemble import available_modes
from .rise_client import RiseClient
from .safety import SafetyConfig
from .transports import available_transports

__all__ = [
    "RGBD",
    "Arm",
    "Calibration",
    "ClientConfig",
    "Command",
    "FlexivArm",
    "FrameRecorder",
    "Intrinsics",
    "Pose",
    "RealSenseCamera",
    "RealSenseConfig",
    "RecordedFrames",
    "RiseClient",
    "SafetyConfig",
    "SimulatedArm",
    "available_modes",
    "available_transports",
    "load_calibration",
    "load_official_calibration",
]
