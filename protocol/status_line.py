"""A live status line: rewritten in place on a terminal, one line every few seconds in a log.

A log file (systemd, docker, CI) must not collect carriage-return-joined repeats of a line
that only a terminal can redraw.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class StatusLine:
    def __init__(self, stream: TextIO = sys.stderr, enabled: bool = True):
        self.stream, self.enabled = stream, enabled
        self.tty = stream.isatty()
        # A terminal can take frequent rewrites; a CI log would drown in them.
        self.interval_s = 0.25 if self.tty else 5.0
        self._last = 0.0
        self._width = 0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self._last < self.interval_s):
            return
        self._last = now
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self, text: str) -> None:
        """Replace the live line with a final one."""
        if not self.enabled:
            return
        prefix = "\r" if self.tty else ""
        self.stream.write(prefix + text.ljust(self._width if self.tty else 0) + "\n")
        self.stream.flush()
        self._width = 0
