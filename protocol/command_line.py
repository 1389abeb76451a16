"""What every rise-* command does alike: the --log-level flag, the log format, the usage exit status."""

from __future__ import annotations

import argparse
import logging

# A mistake the user can fix (a flag, a path, an address, a file): one line on stderr, this status.
EXIT_USAGE = 2
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


def add_log_level(parser: argparse.ArgumentParser, default: str = "INFO") -> None:
    parser.add_argument(
        "--log-level",
        default=default,
        choices=LOG_LEVELS,
        help=f"how much to log: INFO has every request (or connection), WARNING only problems (default: {default})",
    )


def configure_logging(level: str) -> None:
    logging.basicConfig(level=level, format=LOG_FORMAT)
