"""rise-record: record RGB-D frames from a RealSense into a recorded-frame folder."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..arguments import add_options, build_config
from ..options import option, section
from ..status_line import StatusLine
from .realsense import RealSenseCamera, RealSenseConfig, RealSenseError, RealSenseUnavailable
from .writer import FrameRecorder, RecordingError

DESCRIPTION = """\
Record N aligned RGB-D frames from an Intel RealSense into a recorded-frame folder:
color/NNNNNN.png (RGB), depth/NNNNNN.png (16-bit, registered to colour) and intrinsics.json
(colour intrinsics, the device's depth_scale, and each frame's capture time). The folder is
what rise-infer --frames and rise-load --frames read.

Needs the optional extra: pip install "rise-serve[realsense]".
"""

EPILOG = """\
examples:
  rise-record --out recordings/bin1 --frames 100
  rise-record --out recordings/bin1 --frames 300 --fps 15 --serial 817612070563 --width 640 --height 480
"""


@dataclass(frozen=True)
class RecordConfig:
    out: Path = option("new (or empty) folder to record into", metavar="DIR")
    frames: int = option("how many frames to record", metavar="N")
    camera: RealSenseConfig = section("the camera", RealSenseConfig, group="camera")

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError("--frames must be at least 1")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-record",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_options(p, RecordConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        config = build_config(RecordConfig, parser.parse_args(argv))
    except ValueError as exc:
        parser.error(str(exc))
    try:
        camera = RealSenseCamera(config.camera)
        recorder = FrameRecorder(config.out, info={"camera": "Intel RealSense", "serial": config.camera.serial})
    except (ValueError, OSError, RealSenseUnavailable) as exc:  # OSError: exists, is a file, not writable
        print(f"rise-record: error: {exc}", file=sys.stderr)
        return 2
    interrupted = False
    status = StatusLine()
    try:
        with recorder, camera:
            start = time.monotonic()
            for count in range(1, config.frames + 1):
                recorder.add(camera.read())
                rate = count / max(time.monotonic() - start, 1e-9)
                line = f"recording {count}/{config.frames} frames ({rate:.1f} fps) -> {config.out}"
                status.show(line, force=count == config.frames)
            status.done(f"writing the last {len(recorder) - recorder.frames_written} frames ...")
    except KeyboardInterrupt:
        interrupted = True  # the with-block has closed the recorder: what was recorded is kept
    except RealSenseError as exc:
        status.done(f"rise-record: camera error: {exc}")
        return 2
    except RecordingError as exc:
        status.done(f"rise-record: {exc}")
        return 1
    print(f"{'stopped: ' if interrupted else ''}{recorder.frames_written} frames in {config.out}", file=sys.stderr)
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
