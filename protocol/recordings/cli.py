"""rise-record: record RGB-D frames from a RealSense into a recorded-frame folder."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-record",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="new (or empty) folder to record into")
    p.add_argument("--frames", type=int, required=True, metavar="N", help="how many frames to record")
    p.add_argument(
        "--fps",
        type=int,
        default=30,
        metavar="F",
        help="camera frame rate, a mode the camera supports (default %(default)s)",
    )
    p.add_argument(
        "--serial", metavar="S", help="camera serial number (see rs-enumerate-devices; default: the first camera)"
    )
    p.add_argument("--width", type=int, default=1280, metavar="W", help="colour and depth width (default %(default)s)")
    p.add_argument("--height", type=int, default=720, metavar="H", help="colour and depth height (default %(default)s)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be at least 1")
    try:
        config = RealSenseConfig(width=args.width, height=args.height, fps=args.fps, serial=args.serial)
        camera = RealSenseCamera(config)
        recorder = FrameRecorder(args.out, info={"camera": "Intel RealSense", "serial": args.serial})
    except (ValueError, FileExistsError, RealSenseUnavailable) as exc:
        print(f"rise-record: error: {exc}", file=sys.stderr)
        return 2
    interrupted = False
    try:
        with recorder, camera:
            start = time.monotonic()
            for count in range(1, args.frames + 1):
                recorder.add(camera.read())
                rate = count / max(time.monotonic() - start, 1e-9)
                line = f"\rrecording {count}/{args.frames} frames ({rate:.1f} fps) -> {args.out}"
                print(line, end="", file=sys.stderr)
            print(f"\nwriting the last {len(recorder) - recorder.frames_written} frames ...", file=sys.stderr)
    except KeyboardInterrupt:
        interrupted = True  # the with-block has closed the recorder: what was recorded is kept
    except RealSenseError as exc:
        print(f"\nrise-record: camera error: {exc}", file=sys.stderr)
        return 2
    except RecordingError as exc:
        print(f"\nrise-record: {exc}", file=sys.stderr)
        return 1
    print(f"{'stopped: ' if interrupted else ''}{recorder.frames_written} frames in {args.out}", file=sys.stderr)
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
