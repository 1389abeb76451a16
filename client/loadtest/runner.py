"""Run one robot count: send on the open-loop schedules, record a Sample per request.

One dispatcher thread walks every robot's schedule in time order and, SEND_LEAD_S before each
intended time, hands the send to a thread pool, so a robot's next request goes out on time even
while earlier ones wait for the server (open loop). The pool thread assembles the payload and
waits for the intended time itself: on a busy machine the hand-over between two threads is
what made sends late, and it now happens before the send's time, not after it. The pool is
sized for every request that can be outstanding until --timeout; if it is ever exhausted a
send leaves late, which the latency (measured from the intended time) and the send-lag
statistics both show.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

from ...protocol.transport import RequestHints, Transport, TransportError
from ...protocol.wire import ErrorCode, ErrorReply, InferReply, ProtocolError, decode_reply
from .payloads import PayloadTemplate
from .samples import BAD_REPLY, OK, TIMEOUT, TRANSPORT, Sample
from .schedule import Due, make_schedules, merged
from .stats import percentile

MAX_THREADS = 512
START_LEAD_S = 0.05  # the first request may be due at once; leave time to start the threads
SEND_LEAD_S = 0.02  # a send reaches its pool thread this long before its intended time


@dataclass(frozen=True)
class RunPlan:
    robots: int
    hz: float
    duration_s: float
    warmup_s: float = 0.0
    timeout_s: float = 10.0
    seed: int = 0

    @property
    def total_s(self) -> float:
        return self.warmup_s + self.duration_s


def robot_name(robot: int) -> str:
    """The robot id of simulated robot `robot` (in its requests, and the key a fleet routes by)."""
    return f"load-robot-{robot:03d}"


SETTLE_FAILURES = 3  # transport failures in a row that end the wait for an idle server


def settle(transport: Transport, template: PayloadTemplate, timeout_s: float) -> int:
    """Wait until the server is idle: done with any work an earlier run abandoned (timed out).

    One request is sent and waited for: the server answers it only after what is queued ahead
    of it, so a run starts on an idle server instead of inheriting a backlog. Refused as
    'overloaded', it is retried. Returns how many requests this took (the server counts them).
    """
    deadline = time.monotonic() + timeout_s
    sent, last, failed = 0, "no answer", 0
    while (remaining := deadline - time.monotonic()) > 0:
        sent += 1
        try:
            reply = decode_reply(transport.infer(template.payload(f"settle-{sent}", "load-settle"), remaining))
            if not (isinstance(reply, ErrorReply) and reply.code is ErrorCode.OVERLOADED):
                return sent
            last, failed = "overloaded", 0
        except TransportError as exc:
            last, failed = str(exc), failed + 1
            if failed >= SETTLE_FAILURES:  # refused or lost at once, again and again: nobody is there
                raise TransportError(f"the server is not answering ({last})") from exc
        except ProtocolError as exc:  # an answer that is no reply of ours: not a rise-serve there?
            raise TransportError(f"the server's answer to a probe is not a rise-serve reply ({exc.message})") from exc
        time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))
    raise TransportError(f"the server did not work off its backlog within {timeout_s:g} s (last: {last})")


@dataclass(frozen=True)
class LiveStats:
    """A snapshot for the progress display."""

    elapsed_s: float
    sent: int
    ok: int
    errors: dict[str, int]
    in_flight: int
    recent_p50_ms: float | None  # over the last RECENT ok replies
    recent_p99_ms: float | None


RECENT = 200


class LoadRun:
    """`run = LoadRun(plan, templates, transports); run.start(); ... run.snapshot() ...; samples = run.wait()`"""

    def __init__(
        self,
        plan: RunPlan,
        templates: Sequence[PayloadTemplate],
        transports: Sequence[Transport],
        clock: Callable[[], float] = time.monotonic,
    ):
        if len(transports) != plan.robots:
            raise ValueError(f"need one transport per robot: {plan.robots} robots, {len(transports)} transports")
        if not templates:
            raise ValueError("no frames to send")
        self.plan, self.templates, self.transports, self.clock = plan, templates, transports, clock
        self.schedules = make_schedules(plan.robots, plan.hz, plan.seed)
        self.run_id = f"load-{secrets.token_hex(3)}"
        # Robots start at different frames, as robots in different cells would.
        self._offsets = [r * len(templates) // plan.robots for r in range(plan.robots)]
        per_robot = math.ceil(plan.hz * plan.timeout_s) + 1
        self._pool = ThreadPoolExecutor(min(MAX_THREADS, plan.robots * per_robot), thread_name_prefix="rise-load")
        self._dispatcher = threading.Thread(target=self._dispatch, name="rise-load-dispatch", daemon=True)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._samples: list[Sample] = []
        self._futures: list[Future] = []
        self._finished = 0  # sends whose thread returned, whatever happened (a bug counts no outcome)
        self._sent = 0
        self._outcomes: Counter[str] = Counter()
        self._recent: deque[float] = deque(maxlen=RECENT)
        self._start = 0.0

    # ------------------------------------------------------------ control
    def start(self) -> None:
        self._start = self.clock() + START_LEAD_S
        self._dispatcher.start()

    def stop(self) -> None:
        """Send nothing more; requests already out still finish (within the timeout)."""
        self._stop.set()

    def running(self) -> bool:
        """Still sending, or still waiting for replies. Judged by the sends themselves, not by the
        outcomes counted: a send that failed on a bug counts none, and must end the run (wait()
        raises it) rather than keep it waiting for good."""
        with self._lock:
            return self._dispatcher.is_alive() or self._finished < len(self._futures)

    def wait(self) -> list[Sample]:
        """Block until every request has been answered or has timed out; the samples in intended order."""
        if self._dispatcher.ident is not None:  # started (an interrupt may come before start())
            self._dispatcher.join()
        self._pool.shutdown(wait=True)
        for future in self._futures:
            future.result()  # a bug in _send surfaces here instead of vanishing in the pool
        return sorted(self._samples, key=lambda s: (s.intended, s.robot))

    def snapshot(self) -> LiveStats:
        with self._lock:
            recent = sorted(self._recent)
            done = sum(self._outcomes.values())
            return LiveStats(
                elapsed_s=max(0.0, self.clock() - self._start),
                sent=self._sent,
                ok=self._outcomes[OK],
                errors={k: v for k, v in self._outcomes.items() if k != OK},
                in_flight=self._sent - done,
                recent_p50_ms=percentile(recent, 50) if recent else None,
                recent_p99_ms=percentile(recent, 99) if recent else None,
            )

    # ------------------------------------------------------------ threads
    def _dispatch(self) -> None:
        for due in merged(self.schedules, self.plan.total_s):
            delay = self._start + due.time - SEND_LEAD_S - self.clock()
            if (delay > 0 and self._stop.wait(delay)) or self._stop.is_set():
                return
            with self._lock:
                self._sent += 1
                future = self._pool.submit(self._send, due)
                self._futures.append(future)
            future.add_done_callback(self._count_finished)  # outside the lock: it may run at once

    def _count_finished(self, _: Future) -> None:
        with self._lock:
            self._finished += 1

    def _send(self, due: Due) -> None:
        robot = due.robot
        template = self.templates[(self._offsets[robot] + due.seq) % len(self.templates)]
        request_id, robot_id = f"{self.run_id}-r{robot}-{due.seq}", robot_name(robot)
        payload = template.payload(request_id, robot_id)
        hints = RequestHints(request_id, robot_id, template.deadline_ms)
        while (early := self._start + due.time - self.clock()) > 0 and not self._stop.wait(early):
            pass
        if self._stop.is_set():  # stopped while this send waited for its time: it never left
            with self._lock:
                self._sent -= 1
            return
        sent = self.clock() - self._start
        timings, server_ms, retry_after_ms = None, None, None
        try:
            reply = decode_reply(self.transports[robot].infer(payload, self.plan.timeout_s, hints))
            if isinstance(reply, InferReply):
                outcome, timings = OK, reply.timings
                server_ms = (reply.server_send_time - reply.server_receive_time) * 1e3
            else:
                outcome, retry_after_ms = reply.code.value, reply.retry_after_ms
        except TransportError:
            # Judged by the clock, not the exception type: each transport words its timeouts differently.
            outcome = TIMEOUT if self.clock() - self._start - sent >= self.plan.timeout_s else TRANSPORT
        except ProtocolError:
            outcome = BAD_REPLY
        done = self.clock() - self._start
        sample = Sample(
            robot=robot,
            seq=due.seq,
            intended=due.time,
            sent=sent,
            done=done,
            outcome=outcome,
            timings=timings,
            server_ms=server_ms,
            warmup=due.time < self.plan.warmup_s,
            retry_after_ms=retry_after_ms,
        )
        with self._lock:
            self._samples.append(sample)
            self._outcomes[outcome] += 1
            if outcome == OK:
                self._recent.append(sample.latency_ms)
