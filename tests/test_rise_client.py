"""RiseClient against a real rise-serve process over both transports, with a simulated arm."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from helpers import ServerProcess, metric

from rise_serve.client.arm import SimulatedArm
from rise_serve.client.config import ClientConfig
from rise_serve.client.fleet import FleetZenohTransport
from rise_serve.client.fleet_config import FleetConfig
from rise_serve.client.rise_client import RiseClient
from rise_serve.client.transports import make_transport
from rise_serve.protocol.calibration import Calibration
from rise_serve.protocol.frames import RGBD
from rise_serve.protocol.recordings.reader import RecordedFrames

PREFIX = "rise/golden"
# a camera 0.9 m above the table looking straight down, x along the base x axis
LOOKING_DOWN = np.array([[1.0, 0, 0, 0.5], [0, -1, 0, 0], [0, 0, -1, 0.9], [0, 0, 0, 1]])


@pytest.fixture(scope="module")
def server(golden_ckpt, golden_bundle, tmp_path_factory):
    with ServerProcess(golden_ckpt, tmp_path_factory.mktemp("client-server"), "--max-delay-ms", "0") as process:
        yield process


@pytest.fixture(scope="module")
def frames(frames_dir):
    recorded = RecordedFrames(frames_dir)
    return [recorded.frame(i) for i in recorded.indices[:6]]


def config_for(server, transport: str, **overrides) -> ClientConfig:
    endpoint = server.url if transport == "http" else server.zenoh_endpoint
    values = dict(
        transport=transport,
        endpoint=endpoint,
        key_prefix=PREFIX,
        robot_id=f"robot-{transport}",
        calibration=Calibration(base_from_camera=LOOKING_DOWN),
        request_timeout_s=5.0,
    )
    values.update(overrides)
    return ClientConfig(**values)


def captured(frame: RGBD, age: float = 0.0) -> RGBD:
    return RGBD(frame.color, frame.depth, frame.intrinsics, frame.depth_scale, capture_time=time.monotonic() - age)


def run_loop(
    client: RiseClient,
    frames: list[RGBD],
    seconds: float,
    hz: float = 10.0,
    age: float = 0.0,
    min_moves: int = 0,
    max_seconds: float = 60.0,
):
    """A control loop at `hz` for `seconds`, extended (up to `max_seconds`) until `min_moves` moves were made.

    Returns (command, step duration) per tick. The extension keeps the test meaningful on a loaded
    machine, where the first chunk can take a few seconds.
    """
    out, period = [], 1.0 / hz
    start = time.monotonic()
    tick = moves = 0
    while True:
        elapsed = time.monotonic() - start
        if elapsed >= max_seconds or (elapsed >= seconds and moves >= min_moves):
            return out
        t0 = time.monotonic()
        command = client.step(captured(frames[tick % len(frames)], age))
        out.append((command, time.monotonic() - t0))
        moves += command.is_move
        tick += 1
        time.sleep(max(0.0, start + tick * period - time.monotonic()))


@pytest.mark.parametrize("transport", ["zenoh", "http"])
def test_commands_flow_at_the_control_rate_while_inference_runs(server, frames, transport):
    arm = SimulatedArm()
    answered_before = metric(server, "rise_requests_total", transport=transport, outcome="ok")
    with RiseClient(config_for(server, transport), arm=arm) as client:
        start = time.monotonic()
        ticks = run_loop(client, frames, seconds=5.0, min_moves=20)
        elapsed = time.monotonic() - start
        status = client.status
    answered = metric(server, "rise_requests_total", transport=transport, outcome="ok") - answered_before
    commands = [c for c, _ in ticks]
    moves = [c for c in commands if c.is_move]
    assert len(ticks) >= 0.9 * elapsed * 10, "the loop kept its 10 Hz pace"
    assert commands[0].kind == "hold" and commands[0].reason == "waiting for the first chunk"
    assert len(moves) >= 20 and len(arm.commands) == len(moves)
    # A step() that waited for the network would take a round trip on every tick that sent a
    # request, one per answer; a busy machine may stall the odd tick, never one per request.
    assert status.round_trip_ms is not None and answered >= 3
    slow = sum(d * 1e3 >= status.round_trip_ms / 2 for _, d in ticks)
    assert slow < answered / 2, f"step() must not wait for the network: {slow} slow ticks for {answered} answers"
    for move in moves:
        assert np.all(move.position >= np.array([0.2, -0.4, 0.0])) and np.all(move.position <= [0.8, 0.4, 0.4])
        assert np.isfinite(move.position).all() and np.allclose(move.rotation @ move.rotation.T, np.eye(3), atol=1e-9)
    steps = np.linalg.norm(np.diff([m.position for m in moves], axis=0), axis=1)
    assert steps.max() <= 0.03 + 1e-9, "per-tick translation limit"
    assert status.server_timings is not None and status.server_timings.diffusion > 0


def test_fleet_is_picked_by_name_and_goes_to_the_replica_keys(server, frames):
    made = []

    def keep(config: ClientConfig):  # the named transport, kept so the test can look at it
        made.append(make_transport(config))
        return made[-1]

    config = config_for(server, "fleet", fleet=FleetConfig(attempt_timeout_s=20.0), request_timeout_s=30.0)
    with RiseClient(config, transport_factory=keep) as client:
        deadline = time.monotonic() + 60
        while client.status.server_timings is None and time.monotonic() < deadline:
            run_loop(client, frames, seconds=0.5)  # until a chunk arrived (moves need a fast machine)
        status = client.status
    assert status.server_timings is not None and status.error is None
    transport = made[0]
    assert isinstance(transport, FleetZenohTransport) and transport.config.attempt_timeout_s == 20.0
    # the answer came from the server's own replica keys (its id is in the server's log), not the shared key
    assert transport.last_replica is not None and f"replica {transport.last_replica}" in server.log()


def test_stale_actions_are_dropped_under_an_injected_delay(server, frames):
    # frames reach the client 0.8 s after capture (a slow camera pipeline); the round trip adds more
    with RiseClient(config_for(server, "zenoh")) as client:
        deadline = time.monotonic() + 30
        while client.status.round_trip_ms is None and time.monotonic() < deadline:
            run_loop(client, frames, seconds=0.5, age=0.8)
        status = client.status
    assert status.round_trip_ms is not None
    late_s = 0.8 + status.round_trip_ms / 1e3
    # a chunk has 20 actions: on a machine slow enough for all of them to be late, all are dropped
    assert min(20, int(late_s / 0.1) - 1) <= status.dropped_on_arrival <= int(late_s / 0.1) + 2
    assert status.dropped_on_arrival >= 9


def test_frames_too_old_for_any_action_hold(server, frames):
    with RiseClient(config_for(server, "zenoh")) as client:
        ticks = run_loop(client, frames, seconds=2.5, age=2.5)  # every action is due before the reply
    assert all(not c.is_move for c, _ in ticks)


def test_a_server_error_makes_the_client_hold(server, frames):
    far = RGBD(frames[0].color, np.full_like(frames[0].depth, 2900), frames[0].intrinsics)
    arm = SimulatedArm()
    with RiseClient(config_for(server, "http"), arm=arm) as client:
        ticks: list = []
        deadline = time.monotonic() + 60  # until the error reply is in, however slow the server is
        while not any("empty_workspace" in c.reason for c, _ in ticks) and time.monotonic() < deadline:
            ticks += run_loop(client, [far], seconds=1.0)
    reasons = [c.reason for c, _ in ticks]
    assert all(c.kind == "hold" for c, _ in ticks) and not arm.commands
    assert any("empty_workspace" in r for r in reasons)


def test_reset_waits_for_a_fresh_chunk(server, frames):
    with RiseClient(config_for(server, "zenoh"), arm=SimulatedArm()) as client:
        assert any(c.is_move for c, _ in run_loop(client, frames, seconds=1.0, min_moves=1))
        client.reset()
        command = client.step(captured(frames[0]))
        assert command.kind == "hold" and command.reason == "waiting for the first chunk"


def wait_for_moves(phases: dict[str, list], name: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(any(p == name and c.is_move for p, c, _ in records) for records in phases.values()):
            return
        time.sleep(0.2)


def test_client_holds_while_the_server_is_down_and_resumes(golden_ckpt, golden_bundle, frames, tmp_path):
    first = ServerProcess(golden_ckpt, tmp_path, "--max-delay-ms", "0").start()
    clients = {
        t: RiseClient(config_for(first, t, backoff_max_s=1.0, request_timeout_s=2.0), arm=SimulatedArm())
        for t in ("zenoh", "http")
    }
    phases: dict[str, list] = {t: [] for t in clients}
    phase = {"name": "up"}
    stop = threading.Event()

    def loop(transport: str) -> None:
        client = clients[transport]
        tick = 0
        while not stop.is_set():
            command = client.step(captured(frames[tick % len(frames)]))
            phases[transport].append((phase["name"], command, time.monotonic()))
            tick += 1
            time.sleep(0.1)

    threads = [threading.Thread(target=loop, args=(t,)) for t in clients]
    for thread in threads:
        thread.start()
    second = None
    try:
        wait_for_moves(phases, "up", 40)
        phase["name"] = "down"
        first.kill()
        killed_at = time.monotonic()
        time.sleep(6)
        phase["name"] = "restarted"
        second = ServerProcess(
            golden_ckpt, tmp_path, "--max-delay-ms", "0", http_port=first.http_port, zenoh_port=first.zenoh_port
        ).start()
        wait_for_moves(phases, "restarted", 30)  # backoff + one round trip; generous for a loaded machine
    finally:
        stop.set()
        for thread in threads:
            thread.join()
        for client in clients.values():
            client.close()
        if second is not None:
            second.stop()
    for transport, records in phases.items():
        up = [c for p, c, _ in records if p == "up"]
        down = [(c, t) for p, c, t in records if p == "down"]
        again = [c for p, c, _ in records if p == "restarted"]
        assert any(c.is_move for c in up), transport
        # within 4 s of the kill the client holds, and keeps holding while the server is gone
        late = [c for c, t in down if t > killed_at + 4.0]
        assert late and all(c.kind == "hold" for c in late), (transport, [c.reason for c in late])
        assert any("unreachable" in c.reason for c in late), transport
        assert any(c.is_move for c in again), f"{transport} client did not resume after the restart"


def test_every_sent_frame_is_recorded(server, frames, tmp_path):
    from rise_serve.protocol.recordings.writer import FrameRecorder

    recorder = FrameRecorder(tmp_path / "recorded")
    with RiseClient(config_for(server, "zenoh"), arm=SimulatedArm(), recorder=recorder) as client:
        ticks = run_loop(client, frames, seconds=2.0, min_moves=1)
    recorder.close()
    recorded = RecordedFrames(tmp_path / "recorded")
    assert len(recorded) >= 1 and len(recorded) <= len(ticks)
    first = recorded.frame(recorded.indices[0])
    assert np.array_equal(first.color, frames[0].color) and np.array_equal(first.depth, frames[0].depth)
    assert first.capture_time > 0 and first.intrinsics == frames[0].intrinsics
    times = [recorded.frame(i).capture_time for i in recorded.indices]
    assert times == sorted(times)


# These tests need moves, not a particular timing: with 0.3 s between actions a chunk lasts 5.7 s,
# longer than the slowest round trips of a loaded 2-core machine (1.9 s at the default 0.1 s).
SLOW_DT = 0.3


class RealSenseIntrinsics:
    """What pyrealsense2's video_stream_profile.get_intrinsics() returns (the fields RGBD reads)."""

    def __init__(self, fx, fy, ppx, ppy, width, height):
        self.fx, self.fy, self.ppx, self.ppy, self.width, self.height = fx, fy, ppx, ppy, width, height


def test_intrinsics_in_every_accepted_form_reach_the_server(server, frames):
    # a tuple once made the request thread die with AttributeError while step() waited forever
    k = frames[0].intrinsics
    h, w = frames[0].depth.shape
    forms = [
        (k.fx, k.fy, k.cx, k.cy),
        [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]],
        np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]]),
        RealSenseIntrinsics(k.fx, k.fy, k.cx, k.cy, w, h),
    ]
    variants = [RGBD(f.color, f.depth, form, f.depth_scale) for f, form in zip(frames, forms, strict=False)]
    assert all(v.intrinsics == k for v in variants)
    with RiseClient(config_for(server, "http", action_dt_s=SLOW_DT), arm=SimulatedArm()) as client:
        ticks = run_loop(client, variants, seconds=1.0, min_moves=3)
        assert client.status.error is None
    assert sum(c.is_move for c, _ in ticks) >= 3


class BrokenDisk:
    """A frame recorder whose disk fails for the frames in `bad` (runs in the request thread)."""

    def __init__(self, bad: list[RGBD]):
        self.bad = {id(f.color) for f in bad}

    def add(self, frame: RGBD) -> int:
        if id(frame.color) in self.bad:
            raise RuntimeError("disk full")
        return 0


def test_a_failure_in_the_request_thread_holds_with_the_reason_and_recovers(server, frames, caplog):
    bad = RGBD(frames[0].color.copy(), frames[0].depth, frames[0].intrinsics)
    arm = SimulatedArm()
    config = config_for(server, "zenoh", backoff_max_s=0.2, action_dt_s=SLOW_DT)
    with RiseClient(config, arm=arm, recorder=BrokenDisk([bad])) as client:
        with caplog.at_level("ERROR", logger="rise_serve.client.requester"):
            held = run_loop(client, [bad], seconds=1.5)
        status = client.status
        assert status.client_side and not status.unreachable and "RuntimeError: disk full" in status.error
        assert all(not c.is_move and "client-side failure" in c.reason for c, _ in held[2:])
        assert status.consecutive_failures >= 2, "the thread kept retrying"
        tracebacks = [r for r in caplog.records if r.exc_info and "disk full" in r.getMessage()]
        assert len(tracebacks) == 1, "logged with its traceback once, not at every retry"
        assert not arm.commands
        recovered = run_loop(client, frames, seconds=0.5, min_moves=1)
        assert any(c.is_move for c, _ in recovered) and client.status.error is None


def test_the_first_move_is_limited_from_where_the_arm_is(server, frames):
    # 0.55 m outside the workspace box: every target the policy can produce (clipped to the box)
    # is at least that far away, so an unlimited first command would jump > 0.5 m
    start = np.array([0.5, -0.95, 0.2])
    arm = SimulatedArm(position=start)
    with RiseClient(config_for(server, "zenoh", action_dt_s=SLOW_DT), arm=arm) as client:
        ticks = run_loop(client, frames, seconds=1.0, min_moves=3)
    moves = [c for c, _ in ticks if c.is_move]
    assert np.linalg.norm(moves[0].position - start) <= 0.03 + 1e-9
    positions = np.array([start] + [m.position for m in moves])
    assert np.linalg.norm(np.diff(positions, axis=0), axis=1).max() <= 0.03 + 1e-9
    assert positions[-1][1] > start[1], "heading into the workspace"


def test_server_warnings_are_logged_once_and_kept_in_the_status(server, frames, caplog):
    # depth in units of 10 um read as metres x 1e-5: a cloud 3-6 mm from the lens, still answered
    tiny = [RGBD(f.color, f.depth, f.intrinsics, depth_scale=1e-5) for f in frames[:2]]
    with caplog.at_level("WARNING", logger="rise_serve.client"), RiseClient(config_for(server, "http")) as client:
        deadline = time.monotonic() + 60
        answered = 0
        while answered < 2 and time.monotonic() < deadline:
            before = client.status.round_trip_ms
            run_loop(client, tiny, seconds=0.5)
            answered += client.status.round_trip_ms is not None and client.status.round_trip_ms != before
        status = client.status
    assert status.diagnostics is not None and "depth_scale" in [w.code for w in status.warnings]
    assert status.diagnostics.depth_median_m is not None and status.diagnostics.depth_median_m < 0.05
    logged = [r for r in caplog.records if "the server warns depth_scale" in r.getMessage()]
    assert len(logged) == 1 and "robot-http" in logged[0].getMessage()


def test_close_does_not_wait_for_a_reply_still_out(frames):
    # a listener that takes the request and never answers: its reply is request_timeout_s (60 s) away
    with socket.create_server(("127.0.0.1", 0)) as listener:
        endpoint = f"http://127.0.0.1:{listener.getsockname()[1]}"
        client = RiseClient(ClientConfig(transport="http", endpoint=endpoint, request_timeout_s=60.0))
        assert not client.step(captured(frames[0])).is_move
        deadline = time.monotonic() + 30
        while client.requests_in_flight == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert client.requests_in_flight == 1
        started = time.monotonic()
        client.close()
        took = time.monotonic() - started
    assert took < 30, f"close() waited {took:.1f} s for the reply"  # it waited for request_timeout_s + 1
