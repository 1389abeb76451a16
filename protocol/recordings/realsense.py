"""RGB-D frames from an Intel RealSense through pyrealsense2 (the optional `realsense` extra).

Colour is streamed as rgb8 and depth as z16, and depth is aligned to colour (rs.align), so
the intrinsics are the colour camera's and every depth pixel lines up with its colour pixel,
as RISE's preprocessing assumes. depth_scale (metres per unit) is read from the device.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from types import ModuleType, TracebackType
from typing import Any

import numpy as np

from ..frames import RGBD, Intrinsics
from ..options import option

INSTALL_HINT = 'pip install "rise-serve[realsense]"'


class RealSenseUnavailable(ImportError):
    """pyrealsense2 is not installed."""


class RealSenseError(RuntimeError):
    """The camera could not be started or stopped delivering frames."""


def import_pyrealsense2() -> ModuleType:
    try:
        import pyrealsense2
    except ImportError as exc:
        raise RealSenseUnavailable(
            f"recording from a RealSense needs pyrealsense2, which is not installed: {INSTALL_HINT}"
        ) from exc
    return pyrealsense2


@dataclass(frozen=True)
class RealSenseConfig:
    width: int = option("colour (and depth) width in pixels; must be a mode the camera supports", 1280, metavar="W")
    height: int = option("colour (and depth) height in pixels", 720, metavar="H")
    fps: int = option("camera frame rate: a mode the camera supports (6, 15, 30, 60 on D4xx)", 30, metavar="F")
    serial: str | None = option(
        "serial number of the camera to open (rs-enumerate-devices); none: the first", None, metavar="S"
    )
    timeout_ms: int = option("longest wait for one frame before giving up", 5000, metavar="MS")
    settle_frames: int = option("frames discarded after start while auto-exposure settles", 30, metavar="N")

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1 or self.fps < 1:
            raise ValueError(f"width, height and fps must be positive, got {self.width}x{self.height}@{self.fps}")
        if self.timeout_ms < 1 or self.settle_frames < 0:
            raise ValueError("timeout_ms must be positive and settle_frames non-negative")


class RealSenseCamera:
    """`with RealSenseCamera(config) as cam: for frame in cam.frames(): ...`"""

    def __init__(self, config: RealSenseConfig | None = None):
        self.config = config or RealSenseConfig()
        self._rs = import_pyrealsense2()
        self._pipeline: Any = None
        self._align: Any = None
        self.intrinsics: Intrinsics | None = None
        self.depth_scale = 0.0

    def start(self) -> None:
        rs, c = self._rs, self.config
        stream_config = rs.config()
        if c.serial:
            stream_config.enable_device(c.serial)
        stream_config.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        stream_config.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(stream_config)
        except RuntimeError as exc:  # pyrealsense2.error derives from RuntimeError
            camera = f"camera {c.serial}" if c.serial else "a RealSense"
            raise RealSenseError(
                f"could not start {camera} at {c.width}x{c.height} @ {c.fps} fps ({exc}): check that it is plugged "
                "into USB 3, that the serial matches `rs-enumerate-devices`, and that the mode is supported"
            ) from exc
        self._pipeline = pipeline
        try:
            self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
            colour = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            self.intrinsics = Intrinsics(float(colour.fx), float(colour.fy), float(colour.ppx), float(colour.ppy))
            self._align = rs.align(rs.stream.color)
            for _ in range(c.settle_frames):
                self._wait()
        except BaseException:
            self.stop()  # do not leave the camera streaming when start() fails half-way
            raise

    def read(self) -> RGBD:
        """The next aligned frame; capture_time is time.monotonic() when it arrived."""
        if self._pipeline is None or self.intrinsics is None:
            raise RealSenseError("call start() (or use the camera as a context manager) before reading")
        frames = self._wait()
        capture_time = time.monotonic()
        aligned = self._align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            raise RealSenseError("the camera delivered a frameset without both colour and depth")
        # Copies: librealsense reuses a frame's memory once the frame object is released.
        return RGBD(
            color=np.array(color.get_data(), dtype=np.uint8, copy=True),
            depth=np.array(depth.get_data(), dtype=np.uint16, copy=True),
            intrinsics=self.intrinsics,
            depth_scale=self.depth_scale,
            capture_time=capture_time,
        )

    def frames(self) -> Iterator[RGBD]:
        while True:
            yield self.read()

    def stop(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None

    def _wait(self) -> Any:
        try:
            return self._pipeline.wait_for_frames(self.config.timeout_ms)
        except RuntimeError as exc:
            raise RealSenseError(f"no frame from the camera within {self.config.timeout_ms} ms ({exc})") from exc

    def __enter__(self) -> RealSenseCamera:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
