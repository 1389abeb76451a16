"""RiseClient: call `step(rgbd)` once per control tick; it returns (and sends) the arm command.

step() never waits for the network. Background threads (requester.py) ask the server for a new
chunk whenever the actions in hand would run out within one measured round trip (timing.py).
Replies become timed, base-frame chunks; actions already late on arrival are dropped;
overlapping chunks are ensembled; the safety filter shapes the result, measured from the last
command or, when motion (re)starts, from the arm's measured pose. Whenever there is nothing
valid to do (no chunk yet, stale chunks, a frame on another clock, an unknown arm pose, a
server or client-side error, an unreachable server) the command is a hold with its reason,
and nothing is sent to the arm.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import numpy as np

from ..protocol.frames import RGBD
from ..protocol.transport import Transport
from ..protocol.wire import ServerTimings
from .actions import Command, Pose
from .arm import Arm
from .config import ClientConfig
from .ensemble import combine, ensembler
from .execution import ChunkBuffer
from .requester import FrameSink, LinkStatus, Requester
from .safety import SafetyFilter
from .transports import make_transport

log = logging.getLogger(__name__)

__all__ = ["FrameSink", "LinkStatus", "RiseClient", "make_transport"]

POSE_UNKNOWN = (
    "the arm's pose is unknown, so the first move cannot be limited from it: use an arm whose current_pose() "
    "reports it (e.g. FlexivArm(..., read_tcp_pose=...)) or pass start_pose= to RiseClient() or reset()"
)


_MAX_LOGGED_POSE_ERRORS = 16


class ArmPoseError(Exception):
    """The arm's pose could not be read (its __cause__: the driver's exception), or is not a pose."""


def clock_mismatch(skew_s: float, tolerance_s: float) -> str:
    where = "ahead of" if skew_s > 0 else "behind"
    return (
        f"frame capture_time is {abs(skew_s):.1f} s {where} the client clock (more than {tolerance_s:g} s), "
        "so it was taken on another clock (time.time() or a camera timestamp?): stamp frames with "
        "time.monotonic() (the client's clock) or leave capture_time 0 to stamp them on arrival"
    )


class RiseClient:
    """`config.transport` names the transport (client/transports.py). `transport_factory` replaces
    how it is made, e.g. to wrap the named one: `lambda c: Recorded(make_transport(c))`."""

    def __init__(
        self,
        config: ClientConfig,
        arm: Arm | None = None,
        recorder: FrameSink | None = None,
        transport_factory: Callable[[ClientConfig], Transport] = make_transport,
        clock: Callable[[], float] = time.monotonic,
        start_pose: Pose | tuple[np.ndarray, np.ndarray] | None = None,
    ):
        """start_pose: where the arm is, for an arm (or arm=None) that cannot report current_pose()."""
        self.config, self.arm, self.clock = config, arm, clock
        self._weights = ensembler(config.ensemble, **dict(config.ensemble_params))
        self._safety = SafetyFilter(config.safety)
        self._buffer = ChunkBuffer()
        self._requests = Requester(config, self._buffer, transport_factory, clock, recorder)
        self._last_move: Command | None = None
        self._last_move_at = -math.inf  # self.clock() when the last move was sent
        self._ticks_since_move = 0
        self._start_pose = _as_pose(start_pose)
        self._clock_warned = False
        self._pose_errors_logged: set[str] = set()

    # ------------------------------------------------------------ control loop side
    def step(self, rgbd: RGBD) -> Command:
        now = self.clock()
        capture_time = rgbd.capture_time or now  # 0: an unstamped frame, taken now
        skew = capture_time - now
        if abs(skew) > self.config.clock_tolerance_s:
            return self._hold(now, self._refuse_clock(skew))
        self._requests.offer(rgbd, capture_time, now)  # a frame too old is not sent; actions in hand still run
        status = self._requests.status
        if status.error is not None and (status.unreachable or status.client_side or self.config.hold_on_error):
            return self._hold(now, status.error)
        predictions = self._buffer.predictions(now)
        if not predictions:
            reason = "waiting for the first chunk" if self._last_move is None else "no fresh action for this tick"
            return self._hold(now, status.frame_error or reason)
        try:
            reference = self._reference()
        except ArmPoseError as err:
            return self._hold(now, self._report_pose_error(err))
        if reference is None:
            return self._hold(now, POSE_UNKNOWN)
        # The limits are per control tick: from the last move, a call sooner than a tick moves less,
        # so a loop that calls step() at 30 Hz is no faster than one at control_rate_hz.
        ticks = 1.0
        if reference is self._last_move:
            ticks = min(1.0, max(0.0, (now - self._last_move_at) * self.config.control_rate_hz))
        command = self._safety.apply(combine(self._weights, predictions, now), reference, ticks)
        if not command.is_move:
            return self._hold(now, command.reason)
        if self.arm is not None:
            self.arm.send(command)  # first: if it raises, the next tick is not limited from a command never sent
        self._last_move, self._last_move_at, self._ticks_since_move = command, now, 0
        return command

    def _hold(self, now: float, reason: str) -> Command:
        self._ticks_since_move += 1
        return Command.hold(now, reason)

    def _reference(self) -> Command | Pose | None:
        """Where this tick's motion limits are measured from.

        While moving, the previous command. When motion starts, or restarts after a hold longer
        than one tick, the arm's measured pose: the arm may have drifted or been moved. An arm
        that cannot say falls back to the last command (it was told to stay there) or, before
        any, to start_pose; with neither, there is no safe first move.
        """
        last = self._last_move
        if last is not None and self._ticks_since_move <= 1:
            return last
        measured = self._measured_pose(width=None if last is None else last.width)
        if measured is not None:
            return measured
        return last if last is not None else self._start_pose

    def _measured_pose(self, width: float | None) -> Pose | None:
        """The arm's pose now (None: it cannot report one); ArmPoseError when the reading fails or is no pose."""
        if self.arm is None:
            return None
        try:
            measured = self.arm.current_pose()
        except Exception as exc:  # the arm driver's fault, of any type: never move from a guess
            raise ArmPoseError(f"reading the arm's pose failed ({type(exc).__name__}: {exc})") from exc
        if measured is None:
            return None
        try:
            position, rotation = measured
            return Pose(position, rotation, width=width)
        except (ValueError, TypeError) as exc:  # NaN, a wrong shape, not a rotation
            raise ArmPoseError(f"the arm reported an invalid pose ({exc})") from None  # no traceback to log

    def _report_pose_error(self, err: ArmPoseError) -> str:
        """The hold reason; logged once per distinct reason, with the driver's traceback if it raised."""
        reason = f"{err}; holding until the arm reports a valid (position [3], rotation [3, 3]) pose"
        if str(err) not in self._pose_errors_logged and len(self._pose_errors_logged) < _MAX_LOGGED_POSE_ERRORS:
            self._pose_errors_logged.add(str(err))
            log.error("robot %s: %s", self.config.robot_id, reason, exc_info=err.__cause__)
        return reason

    def _refuse_clock(self, skew: float) -> str:
        reason = clock_mismatch(skew, self.config.clock_tolerance_s)
        if not self._clock_warned:
            self._clock_warned = True
            log.warning("robot %s holding: %s", self.config.robot_id, reason)
        self._requests.refuse_frame(reason)
        return reason

    def reset(self, start_pose: Pose | tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Forget buffered chunks and the last command (e.g. between episodes).

        The next move starts again from the arm's measured pose, or from `start_pose` for an arm
        that cannot report one.
        """
        self._requests.reset()
        self._buffer.clear()
        self._last_move = None
        self._start_pose = _as_pose(start_pose)

    @property
    def status(self) -> LinkStatus:
        return self._requests.status

    @property
    def requests_in_flight(self) -> int:
        return self._requests.in_flight

    @property
    def latest_round_trip_ms(self) -> float | None:
        return self.status.round_trip_ms

    @property
    def latest_server_timings(self) -> ServerTimings | None:
        return self.status.server_timings

    def close(self) -> None:
        self._requests.close()

    def __enter__(self) -> RiseClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _as_pose(value: Pose | tuple[np.ndarray, np.ndarray] | None) -> Pose | None:
    if value is None or isinstance(value, Pose):
        return value
    position, rotation = value
    return Pose(position, rotation)
