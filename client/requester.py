"""The request side of RiseClient: frames out on background threads, timed chunks into the buffer.

Nothing here blocks the control loop: `offer()` only decides and enqueues. Each request thread
sends one frame at a time; up to `max_in_flight` are out at once, which only happens when a
round trip is longer than about half a chunk (see timing.py). Every failure becomes a
`LinkStatus` error the control loop holds on, and the next request backs off.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

from ..protocol.diagnostics import Diagnostics, InputWarning
from ..protocol.frames import RGBD
from ..protocol.transport import Transport, TransportError
from ..protocol.wire import ErrorReply, ProtocolError, ServerTimings
from .config import ClientConfig
from .connections import SharedConnection
from .execution import ChunkBuffer, timed_chunk
from .policy_client import PolicyClient
from .reply_checks import unusable_chunk
from .timing import PRIOR_CHUNK_STEPS, RequestPlanner, usable_span

log = logging.getLogger(__name__)
MAX_LOGGED_ERRORS = 64  # distinct client-side errors logged with a traceback, per client
FAILURE_LOG_EVERY_S = 10.0  # a failure that repeats (a busy server's refusals) is logged once per this
CLOSE_WAIT_S = 1.0  # how long close() waits for request threads to finish


class FrameSink(Protocol):
    """Anything with add(frame), e.g. recording.FrameRecorder."""

    def add(self, frame: RGBD) -> int: ...


@dataclass(frozen=True)
class LinkStatus:
    """The latest exchange with the server, and why the client is holding if it is."""

    round_trip_ms: float | None = None
    server_timings: ServerTimings | None = None
    dropped_on_arrival: int = 0  # actions of the last chunk that were already late
    error: str | None = None  # why the client is holding, if a request failed
    unreachable: bool = False  # the error is a transport failure, not a server reply
    client_side: bool = False  # the error happened on this side (processing the frame), not at the server
    consecutive_failures: int = 0
    request_lead_s: float | None = None  # a request goes out when less than this remains covered
    frame_error: str | None = None  # why the last frame was refused before sending (e.g. another clock)
    diagnostics: Diagnostics | None = None  # the server's numbers for the last answered frame

    @property
    def warnings(self) -> tuple[InputWarning, ...]:
        """The server's warnings about the last answered frame (depth scale, workspace, ...)."""
        return self.diagnostics.warnings if self.diagnostics is not None else ()


@dataclass(frozen=True)
class _Request:
    capture_time: float
    sent_at: float
    generation: int


class Requester:
    def __init__(
        self,
        config: ClientConfig,
        buffer: ChunkBuffer,
        transport_factory: Callable[[ClientConfig], Transport],
        clock: Callable[[], float],
        recorder: FrameSink | None = None,
    ):
        self.config, self.clock, self.recorder = config, clock, recorder
        self._buffer = buffer
        self._make_transport = transport_factory
        self._planner = RequestPlanner(
            tick_s=1.0 / config.control_rate_hz,
            margin_s=config.request_margin_s,
            fixed_lead_s=config.request_horizon_s,
            window=config.latency_window,
            prior_s=config.latency_prior_s,
            max_in_flight=config.max_in_flight,
        )
        self._lock = threading.Lock()
        self._work = threading.Condition(self._lock)
        self._jobs: deque[tuple[int, RGBD]] = deque()
        self._in_flight: dict[int, _Request] = {}
        self._ids = itertools.count()
        self._status = LinkStatus()
        self._retry_at = -math.inf
        self._last_sent = -math.inf
        self._generation = 0  # reset() invalidates replies to requests sent before it
        # how long after its frame a chunk stays usable: assumed until the first one arrives
        self._span_s = usable_span(
            PRIOR_CHUNK_STEPS, config.action_dt_s, config.action_offset_steps, config.safety.max_action_age_s
        )
        self._connection = SharedConnection(self._connect)
        self._logged: set[str] = set()
        self._next_failure_log: dict[str, float] = {}  # per kind of failure: when it may be logged again
        self._unlogged_failures: dict[str, int] = {}  # per kind: failures since it was last logged
        self._warned: set[str] = set()  # warning codes already logged: each once per client (one robot)
        self._model_id: str | None = None  # the model whose chunks are buffered
        self._closed = False
        self._threads = [
            threading.Thread(target=self._work_loop, name=f"rise-client-{config.robot_id}-{i}", daemon=True)
            for i in range(config.max_in_flight)
        ]
        for thread in self._threads:
            thread.start()

    # ------------------------------------------------------------ control loop side
    def offer(self, frame: RGBD, capture_time: float, now: float) -> None:
        """Send `frame`, taken at `capture_time`, if the actions in hand (and on the way) run out within the lead.

        The frame is stamped with capture_time only when it is sent: most ticks send nothing. A frame
        older than a chunk's span is never sent (every action of its chunk would be due before it is):
        `status.frame_error` says why, and is cleared by the next frame that is fine.
        """
        with self._lock:  # one lock per control tick: this runs on the control thread
            stale = self._too_old(now - capture_time)
            if self._status.frame_error != stale:
                self._status = replace(self._status, frame_error=stale)
            if stale is not None or self._closed or now < self._retry_at:
                return
            failing = self._status.error is not None
            # after a failure, one probe at a time; otherwise as many as the round trip needs
            if len(self._in_flight) >= (1 if failing else self.config.max_in_flight):
                return
            if not failing and not self._planner.due(now, self._covered_until(now), self._last_sent):
                return
            self._last_sent = now
            if frame.capture_time != capture_time:
                frame = replace(frame, capture_time=capture_time)
            token = next(self._ids)
            self._in_flight[token] = _Request(capture_time, now, self._generation)
            self._jobs.append((token, frame))
            self._work.notify()

    def _too_old(self, age: float) -> str | None:
        """Why a frame `age` seconds old is not worth sending, or None (caller holds the lock)."""
        if age < self._span_s:
            return None
        return (
            f"the frame is {age:.2f} s old, older than a chunk's {self._span_s:.2f} s of actions, so none of them "
            "could be used: is the camera stream stalled, or its capture_time late?"
        )

    def _covered_until(self, now: float) -> float:
        """Until when targets exist, counting the chunks still on their way (caller holds the lock)."""
        end = self._buffer.covered_until(now)
        for request in self._in_flight.values():
            if request.generation == self._generation:
                end = max(end, request.capture_time + self._span_s)
        return end

    def refuse_frame(self, reason: str | None) -> None:
        """Record why the current frame was not sent (None: frames are fine again)."""
        with self._lock:
            if self._status.frame_error != reason:
                self._status = replace(self._status, frame_error=reason)

    @property
    def status(self) -> LinkStatus:
        with self._lock:
            return self._status

    @property
    def in_flight(self) -> int:
        with self._lock:
            return len(self._in_flight)

    def reset(self) -> None:
        with self._lock:
            self._generation += 1
            self._status = LinkStatus()
            self._retry_at = self._last_sent = -math.inf

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._work.notify_all()
        # The transport first: requests still out on it end (their failures are not reported). An HTTP
        # request blocked in a read does not notice, so the wait is bounded: close() and Ctrl-C do not
        # wait up to request_timeout_s for a reply; such a (daemon) thread ends by its timeout, and
        # whatever it gets then is dropped.
        self._connection.close()
        deadline = time.monotonic() + min(CLOSE_WAIT_S, self.config.request_timeout_s)  # one wait for all
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))

    # ------------------------------------------------------------ request thread side
    def _work_loop(self) -> None:
        while True:
            with self._lock:
                while not self._jobs and not self._closed:
                    self._work.wait()
                if self._closed:
                    return
                token, frame = self._jobs.popleft()
                request = self._in_flight[token]
            try:
                self._exchange(frame, request)
            except Exception as exc:  # any bug or bad frame: reported, logged, retried; never a dead thread
                self._client_failure(exc, request)
            finally:
                with self._lock:
                    del self._in_flight[token]

    def _exchange(self, frame: RGBD, request: _Request) -> None:
        c = self.config
        if self.recorder is not None:
            self.recorder.add(frame)
        try:
            with self._connection.use() as policy:
                try:
                    result = policy.infer(frame, deadline_ms=c.deadline_ms)
                except (TransportError, OSError):
                    self._connection.retire(policy)
                    raise
        except (TransportError, OSError) as exc:
            self._failed(request, f"server unreachable: {exc}", unreachable=True, kind="unreachable")
            return
        except ProtocolError as exc:  # the server answered, but not a reply we can read: the link is fine
            self._failed(request, f"unreadable reply from the server: {exc}", kind="bad_reply")
            return
        arrival = self.clock()
        self._log_new_warnings(result.reply.diagnostics)
        if isinstance(result.reply, ErrorReply):
            error = result.reply
            self._failed(
                request,
                f"server error {error.code.value}: {error.message}",
                diagnostics=error.diagnostics,
                kind=error.code.value,
                retry_after_s=None if error.retry_after_ms is None else error.retry_after_ms / 1e3,
            )
            return
        problem = unusable_chunk(result.reply.chunk)
        if problem is not None:
            self._failed(request, f"unusable reply from the server: {problem}", kind="bad_reply")
            return
        chunk = timed_chunk(
            result.reply.chunk,
            frame.capture_time,
            arrival,
            c.action_dt_s,
            c.calibration,
            c.action_offset_steps,
            c.safety.max_action_age_s,
        )
        with self._lock:
            if request.generation != self._generation:
                return  # reset() happened while this request was out
            model_id = result.reply.chunk.model_id
            if self._model_id is not None and model_id != self._model_id:
                # another model now answers (a restart with new weights, a fleet of mixed versions): its
                # chunks are not blended with the last model's
                self._buffer.clear()
                log.warning(
                    "robot %s: the server's model changed from %s to %s; chunks of the old one dropped",
                    c.robot_id,
                    self._model_id,
                    model_id,
                )
            self._model_id = model_id
            timings = result.reply.timings
            self._planner.observe(arrival - request.sent_at, (timings.queue_wait + timings.compute_ms) / 1e3)
            self._span_s = chunk.usable_until - chunk.capture_time
            admission = self._buffer.add(chunk, arrival)
            self._status = LinkStatus(
                round_trip_ms=result.round_trip_ms,
                server_timings=result.reply.timings,
                dropped_on_arrival=admission.dropped,
                request_lead_s=self._planner.lead(),
                frame_error=self._status.frame_error,
                diagnostics=result.reply.diagnostics,
            )
            self._retry_at = -math.inf

    def _log_new_warnings(self, diagnostics: Diagnostics | None) -> None:
        if diagnostics is None:
            return
        for warning in diagnostics.warnings:
            with self._lock:
                new = warning.code not in self._warned and len(self._warned) < MAX_LOGGED_ERRORS
                self._warned.add(warning.code)
            if new:
                log.warning("robot %s: the server warns %s: %s", self.config.robot_id, warning.code, warning.message)

    def _connect(self) -> PolicyClient:
        c = self.config
        return PolicyClient(
            self._make_transport(c), c.robot_id, c.color_encoding, c.depth_encoding, timeout=c.request_timeout_s
        )

    def _client_failure(self, exc: Exception, request: _Request) -> None:
        reason = f"client-side failure while sending a frame: {type(exc).__name__}: {exc}"
        key = f"{type(exc).__name__}: {exc}"
        with self._lock:
            first = key not in self._logged and len(self._logged) < MAX_LOGGED_ERRORS
            if first:
                self._logged.add(key)
        if first:
            log.error("robot %s: %s", self.config.robot_id, reason, exc_info=exc)
        self._failed(request, reason, client_side=True, quiet=first)

    def _failed(
        self,
        request: _Request,
        reason: str,
        unreachable: bool = False,
        client_side: bool = False,
        quiet: bool = False,
        diagnostics: Diagnostics | None = None,
        kind: str = "client",
        retry_after_s: float | None = None,
    ) -> None:
        """Hold on `reason` and retry: after the server's hint when it gave one (it knows when it
        will have room), else after an exponential backoff. A request sent before reset() says
        nothing about the link since: its failure is dropped, as its chunk would be."""
        with self._lock:
            if self._closed:
                return  # close() cut the transport under a request still out
            if request.generation != self._generation:
                return
            failures = self._status.consecutive_failures + 1
            self._status = replace(
                self._status,
                error=reason,
                unreachable=unreachable,
                client_side=client_side,
                consecutive_failures=failures,
                diagnostics=diagnostics or self._status.diagnostics,
            )
            if retry_after_s is not None:
                delay = min(self.config.backoff_max_s, max(0.0, retry_after_s))
            else:
                # the exponent capped: 2.0 ** 1024 overflows, which after a long outage killed every thread
                delay = min(self.config.backoff_max_s, self.config.backoff_min_s * 2.0 ** min(failures - 1, 64))
            now = self.clock()
            self._retry_at = now + delay
            if quiet:
                return
            if now < self._next_failure_log.get(kind, -math.inf):
                self._unlogged_failures[kind] = self._unlogged_failures.get(kind, 0) + 1
                return
            self._next_failure_log[kind] = now + FAILURE_LOG_EVERY_S
            since = self._unlogged_failures.pop(kind, 0)
        more = f"; {since} more like it since the last such message" if since else ""
        log.warning("robot %s holding: %s (retry in %.2f s)%s", self.config.robot_id, reason, delay, more)
