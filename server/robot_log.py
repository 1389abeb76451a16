"""The robots a server has answered recently, for the /debug page (bounded: robots and kept frames)."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from ..protocol.diagnostics import Diagnostics
from ..protocol.frames import RGBD
from ..protocol.wire import ServerTimings

MAX_ROBOTS = 64  # the least recently seen robot is forgotten beyond this
MAX_VIEWS = 16  # frames kept for /debug/robots/<id>/view.png (a 1280x720 frame is ~3.7 MB)


@dataclass(frozen=True)
class LastRequest:
    """A robot's latest answered request. `frame` and `actions` are kept only with --debug-views."""

    robot_id: str
    request_id: str
    transport: str
    seen_at: float  # time.time()
    server_ms: float  # receipt to reply, on the server
    timings: ServerTimings
    diagnostics: Diagnostics | None
    requests: int
    frame: RGBD | np.ndarray | None = None
    actions: np.ndarray | None = None


class RobotLog:
    def __init__(self, keep_views: bool = False, max_robots: int = MAX_ROBOTS, max_views: int = MAX_VIEWS):
        self.keep_views, self.max_robots, self.max_views = keep_views, max_robots, max_views
        self._robots: OrderedDict[str, LastRequest] = OrderedDict()  # least recently seen first
        self._lock = threading.Lock()

    def record(
        self,
        robot_id: str,
        request_id: str,
        transport: str,
        server_ms: float,
        timings: ServerTimings,
        diagnostics: Diagnostics | None,
        frame: RGBD | np.ndarray | None,
        actions: np.ndarray,
    ) -> None:
        with self._lock:
            before = self._robots.pop(robot_id, None)
            keep = self.keep_views and frame is not None
            self._robots[robot_id] = LastRequest(
                robot_id,
                request_id,
                transport,
                time.time(),
                server_ms,
                timings,
                diagnostics,
                (before.requests if before else 0) + 1,
                frame if keep else None,
                np.array(actions) if keep else None,
            )
            while len(self._robots) > self.max_robots:
                self._robots.popitem(last=False)
            with_views = [r for r, last in self._robots.items() if last.frame is not None]
            for robot in with_views[: max(0, len(with_views) - self.max_views)]:  # drop the oldest frames
                last = self._robots[robot]
                self._robots[robot] = replace(last, frame=None, actions=None)

    def recent(self, window_s: float) -> list[LastRequest]:
        """Robots seen within `window_s`, most recent first."""
        cutoff = time.time() - window_s
        with self._lock:
            return [last for last in reversed(self._robots.values()) if last.seen_at >= cutoff]

    def get(self, robot_id: str) -> LastRequest | None:
        with self._lock:
            return self._robots.get(robot_id)
