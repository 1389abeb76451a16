"""RiseClient's timing, first-move and clock rules on a fake clock (engine-free, deterministic).

The fake server answers after a chosen latency measured on the same fake clock, so every run
plays out identically however fast the machine is: the test advances the clock tick by tick
and waits until the request threads have nothing left to do at that instant.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from rise_serve.client.actions import Command
from rise_serve.client.arm import SimulatedArm
from rise_serve.client.config import ClientConfig
from rise_serve.client.rise_client import POSE_UNKNOWN, RiseClient
from rise_serve.client.safety import SafetyConfig
from rise_serve.protocol.frames import RGBD
from rise_serve.protocol.messages import ACTION_LAYOUT
from rise_serve.protocol.rotation import matrix_to_rot6d
from rise_serve.protocol.transport import TransportError
from rise_serve.protocol.wire import (
    ActionChunk,
    ErrorCode,
    ErrorReply,
    InferReply,
    ServerTimings,
    decode_request,
    encode_error,
    encode_reply,
)

TICK = 0.1
READY = np.diag([-1.0, 1.0, -1.0])  # SimulatedArm's rotation
TARGET = np.array([0.5, 0.0, 0.2])  # where the fake policy sends the arm (identity calibration)


class FakeClock:
    """A clock only the test moves; threads may sleep on it until it passes their deadline."""

    def __init__(self) -> None:
        self.now = 0.0
        self._changed = threading.Condition()
        self._deadlines: list[float] = []

    def __call__(self) -> float:
        with self._changed:
            return self.now

    def sleep_until(self, deadline: float) -> None:
        with self._changed:
            self._deadlines.append(deadline)
            while self.now < deadline:
                self._changed.wait()
            self._deadlines.remove(deadline)

    def asleep(self) -> int:
        """Threads still waiting for a later instant."""
        with self._changed:
            return sum(d > self.now for d in self._deadlines)

    def next_deadline(self) -> float:
        with self._changed:
            return min((d for d in self._deadlines if d > self.now), default=float("inf"))

    def advance_to(self, t: float) -> None:
        with self._changed:
            self.now = t
            self._changed.notify_all()


class FakeServer:
    """Stands in for rise-serve: replies with a fixed 20-step chunk after `latency(i)` fake seconds."""

    def __init__(self, clock: FakeClock, latency, target=TARGET, compute_ms: float = 0.0, refuse=lambda i: None):
        self.clock, self.latency, self.target = clock, latency, np.asarray(target, float)
        self.compute_ms = compute_ms  # what the server says it spent (part of the latency)
        self.refuse = refuse  # request index -> retry_after_ms of an `overloaded` refusal, or None to answer
        self.model_id = lambda i: "fake"  # request index -> the model that answers it
        self.spoil = lambda i, chunk: chunk  # request index, a good chunk -> the chunk replied
        self.sent_at: list[float] = []
        self.concurrent = self.most_concurrent = 0
        self._lock = threading.Lock()

    def infer(self, payload: bytes, timeout: float, hints: object = None) -> bytes:
        request = decode_request(payload)
        with self._lock:
            index = len(self.sent_at)
            self.sent_at.append(self.clock())
            self.concurrent += 1
            self.most_concurrent = max(self.most_concurrent, self.concurrent)
        try:
            latency = self.latency(index)
            self.clock.sleep_until(self.sent_at[index] + min(latency, timeout))
            if latency > timeout:
                raise TransportError("timed out")
            retry_after_ms = self.refuse(index)
            if retry_after_ms is not None:
                message = "the server would answer too late; retry after the hinted delay"
                return encode_error(ErrorReply(ErrorCode.OVERLOADED, message, request.request_id, retry_after_ms))
            actions = np.zeros((20, 10), np.float32)
            actions[:, :3] = self.target
            actions[:, 3:9] = matrix_to_rot6d(READY)
            chunk = ActionChunk(request.request_id, self.model_id(index), actions, ACTION_LAYOUT)
            return encode_reply(InferReply(self.spoil(index, chunk), ServerTimings(diffusion=self.compute_ms)))
        finally:
            with self._lock:
                self.concurrent -= 1

    def metadata(self, timeout: float) -> bytes:
        raise NotImplementedError

    def close(self) -> None:
        pass


def settle(client: RiseClient, clock: FakeClock, timeout: float = 20.0) -> None:
    """Wait until every request in flight sleeps in the fake server (none is being processed)."""
    deadline = time.monotonic() + timeout
    while client.requests_in_flight != clock.asleep():
        assert time.monotonic() < deadline, "request threads did not settle"
        time.sleep(0.0002)


FRAME = RGBD(np.zeros((8, 8, 3), np.uint8), np.full((8, 8), 500, np.uint16), (10.0, 10.0, 4.0, 4.0))


SIMULATED = object()  # Sim's default arm: a SimulatedArm at the policy's target


class Sim:
    def __init__(self, latency, arm=SIMULATED, frame=FRAME, target=TARGET, compute_ms=0.0, refuse=lambda i: None,
                 **overrides):  # fmt: skip
        self.clock = FakeClock()
        self.server = FakeServer(self.clock, latency, target, compute_ms, refuse)
        config = ClientConfig(**{"transport": "http", "endpoint": "http://fake:1", **overrides})
        arm = SimulatedArm(position=target) if arm is SIMULATED else arm
        self.arm = arm
        self.client = RiseClient(config, arm=arm, transport_factory=lambda _: self.server, clock=self.clock)
        self.frame, self.tick, self.last_call = frame, 0, 0.0
        self.commands: list[Command] = []

    def run(self, ticks: int, frame: RGBD | None = None, tick_s: float = TICK) -> list[Command]:
        """`ticks` calls of step(), `tick_s` apart on the fake clock (after the calls made before)."""
        out = []
        for _ in range(ticks):
            now = self.tick * TICK if tick_s == TICK else self.last_call + tick_s
            self.last_call = now
            while self.clock.next_deadline() <= now:  # replies arrive between ticks, each at its own time
                self.clock.advance_to(self.clock.next_deadline())
                settle(self.client, self.clock)
            self.clock.advance_to(now)
            settle(self.client, self.clock)
            out.append(self.client.step(frame or self.frame))
            settle(self.client, self.clock)
            self.tick += 1
        self.commands += out
        return out

    def close(self) -> None:
        self.clock.advance_to(self.clock.now + 60.0)  # let requests still out finish
        self.client.close()


def after_first_move(commands: list[Command]) -> list[Command]:
    first = next(i for i, c in enumerate(commands) if c.is_move)
    return commands[first:]


def jittered(base: float, seed: int = 0):
    """base plus exponential jitter (mean 5 ms + 5 % of base), one draw per request."""
    draws = np.random.default_rng(seed).exponential(0.005 + 0.05 * base, 10_000)
    return lambda i: base + float(draws[i])


@pytest.fixture
def sims():
    made: list[Sim] = []

    def make(*args, **kwargs) -> Sim:
        made.append(Sim(*args, **kwargs))
        return made[-1]

    yield make
    for sim in made:
        sim.close()


# ------------------------------------------------------------------------- when to ask


@pytest.mark.parametrize(("latency", "allowed_holds"), [(0.0, 0), (0.2, 0), (0.5, 0), (0.8, 0), (1.2, 3)])
def test_defaults_keep_moving_once_the_first_chunk_arrived(sims, latency, allowed_holds):
    sim = sims(jittered(latency))
    moving = after_first_move(sim.run(300))
    holds = [c.reason for c in moving if not c.is_move]
    assert len(moving) > 250 and len(holds) <= allowed_holds, holds
    # one request at a time while a round trip is well under half a chunk (1.9 s of actions); 1.2 s is
    # more than half of it: only overlapping requests keep up (never more than max_in_flight, 3: the
    # client has that many request threads, so that bound holds by construction and is not asserted)
    if latency < 0.8:
        assert sim.server.most_concurrent == 1
    elif latency >= 1.0:
        assert sim.server.most_concurrent >= 2


def test_the_old_fixed_horizon_and_age_limit_stutter(sims):
    # main's defaults, now explicit: ask when 1 s of actions remains, ignore frames older than 1 s
    sim = sims(jittered(0.5), request_horizon_s=1.0, max_in_flight=1, safety=SafetyConfig(max_action_age_s=1.0))
    moving = after_first_move(sim.run(300))
    holds = sum(not c.is_move for c in moving)
    # each chunk is usable for 1 s after its frame; with 0.5 s round trips one request at a time
    # yields about 0.5 s of fresh actions per ~0.6 s
    assert holds > 0.15 * len(moving)


def test_requests_go_out_one_round_trip_plus_margin_and_a_tick_ahead(sims):
    sim = sims(lambda i: 0.5)
    sim.run(200)
    intervals = np.diff(sim.server.sent_at[6:])  # after the prior (5 round trips) has given way
    # a chunk covers 1.9 s after its frame; asked for when less than 0.5 + 0.1 + 0.1 s of it remains
    assert np.allclose(intervals, 1.9 - 0.7, atol=TICK + 1e-9), intervals
    assert sim.client.status.request_lead_s == pytest.approx(0.7)
    assert sim.server.most_concurrent == 1, "no second request while one round trip covers the gap"


def test_the_prior_keeps_requests_early_until_round_trips_are_measured(sims):
    sim = sims(lambda i: 0.05, latency_prior_s=1.0)
    sim.run(40)
    first_intervals = np.diff(sim.server.sent_at[:3])
    assert np.all(first_intervals <= 1.9 - 1.0 - 0.1 - 0.1 + TICK + 1e-9), first_intervals
    sim.run(200)
    later = np.diff(sim.server.sent_at[-5:])
    assert np.all(later >= 1.9 - 0.05 - 0.2 - TICK - 1e-9), later


def test_long_round_trips_are_pipelined_within_max_in_flight(sims):
    # N requests spread evenly arrive R / N apart; each chunk lasts 1.9 s after its frame, so no gap
    # opens while R + R / N <= 1.9 s: 1.2 s round trips need two at a time
    sim = sims(lambda i: 1.2, max_in_flight=2)
    commands = after_first_move(sim.run(300))
    assert sim.server.most_concurrent == 2
    assert sum(not c.is_move for c in commands) <= 1, "at most the start-up tick before the first overlap"
    single = sims(lambda i: 1.2, max_in_flight=1)
    assert sum(not c.is_move for c in after_first_move(single.run(300))) > 60, "one at a time cannot keep up"


def test_requests_are_not_sent_faster_than_the_server_works_on_them(sims):
    # 1.4 s round trips of which the server spends 0.9 s: closer requests would only queue there
    sim = sims(lambda i: 1.4, compute_ms=900.0)
    sim.run(200)
    assert np.diff(sim.server.sent_at[6:]).min() >= 1.25 * 0.9 - 1e-9
    assert sim.server.most_concurrent == 2


def test_an_explicit_request_horizon_is_used_as_given(sims):
    sim = sims(lambda i: 0.2, request_horizon_s=1.5)
    sim.run(100)
    assert np.allclose(np.diff(sim.server.sent_at[2:]), 0.4, atol=TICK + 1e-9)


# ------------------------------------------------------------------------- refusals


def test_a_refused_request_is_retried_after_the_servers_hint_not_a_blind_backoff(sims, caplog):
    # the first six requests are refused with a 0.7 s hint; exponential backoff would wait 0.1, 0.2, 0.4 ...
    sim = sims(lambda i: 0.05, refuse=lambda i: 700 if i < 6 else None)
    with caplog.at_level(logging.WARNING, logger="rise_serve.client.requester"):
        sim.run(80)
    retries = np.diff(sim.server.sent_at[:7])
    assert np.allclose(retries, 0.7 + 0.05, atol=TICK + 1e-9), retries  # hint after each 50 ms round trip
    assert any(c.is_move for c in sim.commands), "answered once the server had room"
    assert sim.client.status.error is None
    held = [r.getMessage() for r in caplog.records if "holding" in r.getMessage()]
    assert len(held) == 1 and "overloaded" in held[0], "a repeated refusal is logged once per 10 s, not six times"


def test_a_refusal_hint_is_capped_by_backoff_max(sims):
    sim = sims(lambda i: 0.05, refuse=lambda i: 60_000 if i < 2 else None, backoff_max_s=1.5)
    sim.run(60)
    assert np.allclose(np.diff(sim.server.sent_at[:3]), 1.5 + 0.05, atol=TICK + 1e-9)


def test_repeated_refusals_are_summed_up_in_the_next_message(sims, caplog):
    sim = sims(lambda i: 0.05, refuse=lambda i: 300)  # a server that never has room
    with caplog.at_level(logging.WARNING, logger="rise_serve.client.requester"):
        sim.run(150)  # 15 s: refused every ~0.4 s
    held = [r.getMessage() for r in caplog.records if "holding" in r.getMessage()]
    assert len(held) == 2, held
    assert "more like it since the last such message" in held[1]
    count = int(held[1].rsplit("; ", 1)[1].split()[0])
    assert 20 <= count <= 26, held[1]  # the ~24 refusals of the 10 s between the two messages


# ------------------------------------------------------------------------- first move


def test_the_first_move_starts_from_the_arms_measured_pose(sims):
    start = TARGET + np.array([0.0, 0.5, 0.0])  # 0.5 m from the policy's target
    arm = SimulatedArm(position=start)
    sim = sims(lambda i: 0.3, arm=arm)
    moves = [c for c in sim.run(40) if c.is_move]
    assert np.linalg.norm(moves[0].position - start) <= 0.03 + 1e-12
    assert moves[0].clipped
    steps = np.linalg.norm(np.diff([m.position for m in moves], axis=0), axis=1)
    assert steps.max() <= 0.03 + 1e-12


def test_calling_step_faster_than_the_control_rate_does_not_move_the_arm_faster(sims):
    start = TARGET + np.array([0.0, 0.5, 0.0])
    sim = sims(lambda i: 0.05, arm=SimulatedArm(position=start))
    sim.run(8)  # at the control rate (10 Hz): the first chunk is in, the arm on its way
    moved = [c for c in sim.run(25, tick_s=0.02) if c.is_move]  # then step() at 50 Hz for half a second
    assert len(moved) >= 20
    span = np.linalg.norm(moved[-1].position - moved[0].position)
    # 0.03 m per 0.1 s tick is 0.3 m/s: about 0.14 m over these 0.48 s, not 0.03 m per call (0.72 m)
    assert 0.1 < span <= 0.3 * 0.02 * (len(moved) - 1) + 1e-9
    steps = np.linalg.norm(np.diff([m.position for m in moved], axis=0), axis=1)
    assert steps.max() <= 0.03 * 0.2 + 1e-9


def test_a_long_outage_does_not_stop_the_request_threads(sims):
    # failures in a row past 1 024: the backoff's 2 ** failures overflowed and every request thread died
    outage = 1_100
    sim = sims(lambda i: 10.0 if i < outage else 0.005, request_timeout_s=0.01, backoff_min_s=0.01, backoff_max_s=0.05)
    while len(sim.server.sent_at) < outage - 50:
        assert not any(c.is_move for c in sim.run(10))
    assert sim.client.status.consecutive_failures >= 1_025
    assert any(c.is_move for c in sim.run(60)), "the server is back: the arm moves again"


def test_after_a_long_hold_motion_restarts_from_where_the_arm_is(sims):
    arm = SimulatedArm(position=TARGET)
    sim = sims(lambda i: 0.3, arm=arm)
    sim.run(30)
    assert sim.commands[-1].is_move
    moved_to = TARGET + np.array([0.0, -0.4, 0.0])
    arm.position = moved_to.copy()  # someone moves the arm while the client is not commanding it
    held = sim.run(25, frame=RGBD(FRAME.color, FRAME.depth, FRAME.intrinsics, capture_time=-100.0))  # refused
    assert all(not c.is_move for c in held)
    restart = next(c for c in sim.run(40) if c.is_move)
    assert np.linalg.norm(restart.position - moved_to) <= 0.03 + 1e-12


def test_an_arm_that_cannot_report_its_pose_waits_for_a_start_pose(sims):
    sim = sims(lambda i: 0.3, arm=None)  # the caller sends the commands; the client cannot see the arm
    held = sim.run(20)
    assert all(c.reason == POSE_UNKNOWN for c in held[5:])
    start = TARGET + np.array([0.3, 0.0, 0.0])
    sim.client.reset(start_pose=(start, READY))
    first = next(c for c in sim.run(20) if c.is_move)
    assert np.linalg.norm(first.position - start) <= 0.03 + 1e-12


class FaultyArm(SimulatedArm):
    """A SimulatedArm whose pose readings and sends fail as the test says."""

    def __init__(self, position, read=None, fail_sends=()):
        super().__init__(position=position)
        self.read = read  # None: the true pose; else a callable returning the reading (or raising)
        self.fail_sends, self.sends = set(fail_sends), 0

    def current_pose(self):
        return super().current_pose() if self.read is None else self.read()

    def send(self, command: Command) -> None:
        self.sends += 1
        if self.sends in self.fail_sends:
            raise ConnectionError("arm controller did not acknowledge")
        super().send(command)


def broken_driver():
    raise TimeoutError("no pose from the controller")


@pytest.mark.parametrize(
    ("read", "says"),
    [
        (broken_driver, "reading the arm's pose failed (TimeoutError: no pose from the controller)"),
        (lambda: (np.array([0.5, np.nan, 0.2]), READY), "invalid pose (a pose must be finite)"),
        (lambda: (TARGET, np.eye(3) * 2), "not a rotation matrix"),
        (lambda: (TARGET,), "invalid pose"),
    ],
)
def test_a_failing_or_invalid_pose_reading_holds_and_says_why(sims, caplog, read, says):
    arm = FaultyArm(TARGET, read=read)
    sim = sims(lambda i: 0.3, arm=arm)
    with caplog.at_level(logging.ERROR, logger="rise_serve.client.rise_client"):
        held = sim.run(20)  # step() returns holds; it does not raise into the control loop
    assert all(not c.is_move for c in held) and not arm.commands
    assert says in held[-1].reason and "holding until the arm reports a valid" in held[-1].reason
    assert len([r for r in caplog.records if says in r.getMessage()]) == 1, "logged once, not every tick"
    arm.read = None  # the driver recovers
    assert any(c.is_move for c in sim.run(5))


def test_a_command_the_arm_refused_is_not_where_the_next_one_is_limited_from(sims):
    start = TARGET + np.array([0.0, 0.5, 0.0])  # far from the target: every move is clipped to the step limit
    arm = FaultyArm(start, fail_sends={3})
    sim = sims(lambda i: 0.3, arm=arm)
    raised = 0
    for _ in range(40):
        try:
            sim.run(1)
        except ConnectionError:
            raised += 1
            sim.tick += 1
    assert raised == 1 and len(arm.commands) >= 5
    steps = np.linalg.norm(np.diff([start] + [c.position for c in arm.commands], axis=0), axis=1)
    assert steps.max() <= 0.03 + 1e-12, steps  # measured between the commands the arm accepted


# ------------------------------------------------------------------------- reset


def test_a_failure_of_a_request_sent_before_reset_is_not_held_on_after_it(sims):
    # request 0 is refused with a 5 s hint after 0.5 s; request 1, sent after the reset, takes 1.2 s
    sim = sims(lambda i: 0.5 if i == 0 else 1.2, refuse=lambda i: 5000 if i == 0 else None)
    sim.run(2)
    assert sim.client.requests_in_flight == 1
    sim.client.reset()
    sim.run(8)  # t = 0.9 s: request 0's refusal came at 0.5 s, after the reset
    assert len(sim.server.sent_at) == 2, "the reset sent a fresh request at once"
    assert sim.client.status.error is None and sim.client.status.consecutive_failures == 0
    moves = [c for c in sim.run(30) if c.is_move]  # request 1's chunk at 1.4 s
    assert moves, "the stale refusal's 5 s hint did not hold the fresh chunk back"


# ------------------------------------------------------------------------- clocks


def test_a_frame_on_another_clock_holds_with_the_clock_to_use(sims, caplog):
    sim = sims(lambda i: 0.2)
    wall = RGBD(FRAME.color, FRAME.depth, FRAME.intrinsics, capture_time=time.time())
    with caplog.at_level(logging.WARNING, logger="rise_serve.client.rise_client"):
        held = sim.run(20, frame=wall)
    assert all(not c.is_move and "time.monotonic()" in c.reason and "ahead of" in c.reason for c in held)
    assert sim.server.sent_at == [], "nothing is sent for frames whose actions could never be timed"
    assert "another clock" in sim.client.status.frame_error
    assert len([r for r in caplog.records if "another clock" in r.getMessage()]) == 1, "warned once"
    moving = after_first_move(sim.run(30))  # unstamped frames are stamped on arrival
    assert moving and sim.client.status.frame_error is None


def test_a_frame_far_in_the_past_is_refused_too(sims):
    sim = sims(lambda i: 0.2)
    sim.clock.advance_to(1000.0)
    sim.tick = 10_000
    old = RGBD(FRAME.color, FRAME.depth, FRAME.intrinsics, capture_time=1.0)
    assert "behind the client clock" in sim.run(1, frame=old)[0].reason


def test_frames_older_than_a_chunk_are_not_sent_and_the_hold_says_why(sims):
    sim = sims(lambda i: 0.05)
    moving = after_first_move(sim.run(20))  # fresh frames: moving
    assert moving
    sent = len(sim.server.sent_at)
    held = []
    for _ in range(40):  # then the camera's frames arrive 2.55 s after capture (a chunk spans 1.9 s)
        stale = RGBD(FRAME.color, FRAME.depth, FRAME.intrinsics, capture_time=(sim.tick * TICK) - 2.55)
        held += sim.run(1, frame=stale)
    assert len(sim.server.sent_at) == sent, "none of their actions could be used: nothing is sent"
    assert not held[-1].is_move and "older than a chunk" in held[-1].reason
    assert "2.55 s old" in sim.client.status.frame_error


@pytest.mark.parametrize(
    ("spoil", "says"),
    [
        (lambda c: replace(c, layout=(*c.layout[:9], "force")), "are not RISE's"),
        (lambda c: replace(c, frame="base"), "'base' frame"),
        (lambda c: replace(c, request_id="someone-else-1"), "answers request 'someone-else-1'"),
        # not the link's fault: the connection is kept (a Zenoh session was rebuilt for each)
        (lambda c: replace(c, actions=np.full_like(c.actions, np.nan)), "unreadable reply"),
    ],
    ids=["layout", "frame", "request id", "NaN actions"],
)
def test_a_reply_the_client_cannot_execute_holds_the_arm_and_says_why(sims, spoil, says):
    sim = sims(lambda i: 0.05)
    sim.server.spoil = lambda i, chunk: spoil(chunk)
    commands = sim.run(20)
    assert not any(c.is_move for c in commands)
    assert says in commands[-1].reason and sim.client.status.unreachable is False


def test_chunks_of_a_model_that_was_replaced_are_not_blended_with_the_new_ones(sims, caplog):
    # the new model (from request 2 on) sends the arm 2 cm further along y than the old one
    sim = sims(lambda i: 0.05, ensemble="rise-act")
    sim.server.model_id = lambda i: "old" if i < 2 else "new"

    def new_target(i: int, chunk: ActionChunk) -> ActionChunk:
        if i < 2:
            return chunk
        actions = chunk.actions.copy()
        actions[:, 1] += 0.02
        return replace(chunk, actions=actions)

    sim.server.spoil = new_target
    with caplog.at_level(logging.WARNING):
        ys = [c.position[1] for c in sim.run(40) if c.is_move]
    assert "model changed from old to new" in caplog.text
    # each command follows one model: a blend of the two would lie between them
    assert set(np.round(ys, 9)) == {round(TARGET[1], 9), round(TARGET[1] + 0.02, 9)}, ys
