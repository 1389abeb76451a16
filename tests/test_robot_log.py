"""The /debug page's memory of robots is bounded: robots, and the frames kept for views."""

from __future__ import annotations

import numpy as np

from rise_serve.protocol.wire import ServerTimings
from rise_serve.server.robot_log import RobotLog


def record(log: RobotLog, robot: str) -> None:
    frame = np.zeros((2, 6), dtype=np.float32)  # stands in for a frame: only kept or not matters here
    log.record(robot, "r", "http", 10.0, ServerTimings(), None, frame, np.zeros((20, 10)))


def test_robots_and_kept_frames_are_bounded():
    log = RobotLog(keep_views=True, max_robots=3, max_views=2)
    for robot in ("a", "b", "c", "d", "b"):
        record(log, robot)
    recent = log.recent(60)
    assert [r.robot_id for r in recent] == ["b", "d", "c"]  # "a" forgotten, most recent first
    assert [r.requests for r in recent] == [2, 1, 1]
    assert [r.frame is not None for r in recent] == [True, True, False]  # only the two newest keep a frame


def test_without_debug_views_no_frame_is_kept():
    log = RobotLog(keep_views=False)
    record(log, "a")
    last = log.get("a")
    assert last is not None and last.frame is None and last.actions is None
