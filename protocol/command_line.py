"""What every rise-* command does alike: the --log-level flag, the log format, the usage exit status."""

from __future__ import annotations

import argparse
import logging
import os

# A mistake the user can fix (a flag, a path, an address, a file): one line on stderr, this status.
EXIT_USAGE = 2
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
# ONNX Runtime's Linux wheels (1.32 here) include usage telemetry (1DS: process, session, model and
# error events) and keep a device id in ~/.cache/Microsoft; this variable, read once when ONNX
# Runtime starts, turns all of it off.
ORT_TELEMETRY_ENV = "ORT_DISABLE_TELEMETRY"


def add_log_level(
    parser: argparse.ArgumentParser, default: str = "INFO", info_has: str = "every request (or connection)"
) -> None:
    """`info_has`: what this command logs at INFO, for the flag's help."""
    parser.add_argument(
        "--log-level",
        default=default,
        choices=LOG_LEVELS,
        help=f"how much to log: INFO has {info_has}, WARNING only problems (default: {default})",
    )


# libraries that log each HTTP exchange at INFO: a command's own INFO lines would drown in them
_CHATTY_AT_INFO = ("httpx", "httpcore")


def configure_logging(level: str) -> None:
    logging.basicConfig(level=level, format=LOG_FORMAT)
    if level != "DEBUG":
        for name in _CHATTY_AT_INFO:
            logging.getLogger(name).setLevel(logging.WARNING)


def onnxruntime_telemetry_off() -> None:
    """For the commands that run ONNX Runtime, before it starts: a robot's server sends nothing
    home by default. A user who sets ORT_DISABLE_TELEMETRY themselves (0 to allow it) decides."""
    os.environ.setdefault(ORT_TELEMETRY_ENV, "1")
