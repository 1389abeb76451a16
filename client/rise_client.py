"""RiseClient: call `step(rgbd)` once per control tick; it returns (and sends) the arm command.

step() never waits for the network. A background thread asks the server for a new chunk
whenever fewer than `request_horizon_s` seconds of actions remain buffered, using the
newest frame. Replies become timed, base-frame chunks; actions already late on arrival are
dropped; overlapping chunks are ensembled; the safety filter shapes the result. Whenever
there is nothing valid to do (no chunk yet, stale chunks, server error or unreachable) the
command is a hold with its reason, and nothing is sent to the arm.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from ..protocol.frames import RGBD
from ..protocol.transport import Transport, TransportError
from ..protocol.wire import ErrorReply, ProtocolError, ServerTimings
from .actions import Command
from .arm import Arm
from .config import ClientConfig
from .ensemble import combine, ensembler
from .execution import ChunkBuffer, timed_chunk
from .policy_client import PolicyClient
from .safety import SafetyFilter
from .transports import make_transport

log = logging.getLogger(__name__)


class FrameSink(Protocol):
    """Anything with add(frame), e.g. recording.FrameRecorder."""

    def add(self, frame: RGBD) -> int: ...


@dataclass(frozen=True)
class LinkStatus:
    """The latest exchange with the server."""

    round_trip_ms: float | None = None
    server_timings: ServerTimings | None = None
    dropped_on_arrival: int = 0  # actions of the last chunk that were already late
    error: str | None = None  # why the client is holding, if because of the server
    unreachable: bool = False  # the error is a transport failure, not a server reply
    consecutive_failures: int = 0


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
    ):
        self.config, self.arm, self.recorder, self.clock = config, arm, recorder, clock
        self._make_transport = transport_factory
        self._policy: PolicyClient | None = None
        self._weights = ensembler(config.ensemble, **dict(config.ensemble_params))
        self._safety = SafetyFilter(config.safety)
        self._buffer = ChunkBuffer()
        self._status = LinkStatus()
        self._last_move: Command | None = None
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending_frame: RGBD | None = None
        self._in_flight = False
        self._retry_at = 0.0
        self._generation = 0  # reset() invalidates replies to requests sent before it
        self._closed = False
        self._thread = threading.Thread(target=self._request_loop, name=f"rise-client-{config.robot_id}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ control loop side
    def step(self, rgbd: RGBD) -> Command:
        now = self.clock()
        if rgbd.capture_time == 0.0:  # unstamped frame: taken now
            rgbd = RGBD(rgbd.color, rgbd.depth, rgbd.intrinsics, rgbd.depth_scale, capture_time=now)
        self._maybe_request(rgbd, now)
        with self._lock:
            status = self._status
        if status.error is not None and (status.unreachable or self.config.hold_on_error):
            return Command.hold(now, status.error)
        predictions = self._buffer.predictions(now, oldest_capture=now - self.config.safety.max_action_age_s)
        if not predictions:
            reason = "waiting for the first chunk" if self._last_move is None else "no fresh action for this tick"
            return Command.hold(now, reason)
        command = self._safety.apply(combine(self._weights, predictions, now), self._last_move)
        if command.is_move:
            self._last_move = command
            if self.arm is not None:
                self.arm.send(command)
        return command

    def _maybe_request(self, rgbd: RGBD, now: float) -> None:
        with self._lock:
            wanted = self._buffer.horizon(now) < self.config.request_horizon_s or self._status.error is not None
            if wanted and not self._in_flight and now >= self._retry_at:
                self._pending_frame = rgbd
                self._in_flight = True
                self._wake.notify()

    def reset(self) -> None:
        """Forget buffered chunks and the last command (e.g. between episodes)."""
        with self._lock:
            self._generation += 1
            self._buffer.clear()
            self._last_move = None
            self._status = LinkStatus()

    @property
    def status(self) -> LinkStatus:
        with self._lock:
            return self._status

    @property
    def latest_round_trip_ms(self) -> float | None:
        return self.status.round_trip_ms

    @property
    def latest_server_timings(self) -> ServerTimings | None:
        return self.status.server_timings

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._wake.notify()
        self._thread.join(self.config.request_timeout_s + 1)
        if self._policy is not None:
            self._policy.close()

    def __enter__(self) -> RiseClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ request thread side
    def _request_loop(self) -> None:
        while True:
            with self._lock:
                while self._pending_frame is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                frame, self._pending_frame, generation = self._pending_frame, None, self._generation
                assert frame is not None  # the wait ends with a frame, or on close (returned above)
            try:
                self._request(frame, generation)
            finally:
                with self._lock:
                    self._in_flight = False

    def _request(self, frame: RGBD, generation: int) -> None:
        c = self.config
        try:
            if self._policy is None:
                self._policy = PolicyClient(
                    self._make_transport(c), c.robot_id, c.color_encoding, c.depth_encoding, timeout=c.request_timeout_s
                )
            if self.recorder is not None:
                self.recorder.add(frame)
            result = self._policy.infer(frame, deadline_ms=c.deadline_ms)
        except (TransportError, ProtocolError, OSError) as exc:
            self._failed(f"server unreachable: {exc}", unreachable=True)
            return
        arrival = self.clock()
        if isinstance(result.reply, ErrorReply):
            self._failed(f"server error {result.reply.code.value}: {result.reply.message}", unreachable=False)
            return
        chunk = timed_chunk(
            result.reply.chunk, frame.capture_time, arrival, c.action_dt_s, c.calibration, c.action_offset_steps
        )
        with self._lock:
            if generation != self._generation:
                return  # reset() happened while this request was out
            admission = self._buffer.add(chunk, arrival)
            self._status = LinkStatus(
                round_trip_ms=result.round_trip_ms,
                server_timings=result.reply.timings,
                dropped_on_arrival=admission.dropped,
            )
            self._retry_at = 0.0

    def _failed(self, reason: str, unreachable: bool) -> None:
        with self._lock:
            failures = self._status.consecutive_failures + 1
            self._status = LinkStatus(
                round_trip_ms=self._status.round_trip_ms,
                server_timings=self._status.server_timings,
                error=reason,
                unreachable=unreachable,
                consecutive_failures=failures,
            )
            delay = min(self.config.backoff_max_s, self.config.backoff_min_s * 2 ** (failures - 1))
            self._retry_at = self.clock() + delay
        log.warning("robot %s holding: %s (retry in %.2f s)", self.config.robot_id, reason, delay)
        if unreachable and self._policy is not None:
            # A fresh transport re-resolves and re-connects; the old one may be wedged.
            self._policy.close()
            self._policy = None
