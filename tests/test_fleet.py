"""A fleet on loopback: rise-router, rise-serve replicas behind it, robots on FleetZenohTransport.

Real processes throughout: the router and every replica are subprocesses on free ports; the
robots are threads in this process, each with its own Zenoh session, sending recorded
frames in a closed loop. Each test shows that both replicas serve, stops one (a drain on
SIGTERM, or a crash on SIGKILL), and checks that every robot gets answers again within
FAILOVER_BOUND_S plus what queueing on one replica costs, that only the stopped replica's
robots move, and that no call fails.

Time bounds follow this machine's own speed where the speed is not the point: the failover
allowance adds twice the slowest answer seen while both replicas served (the survivor now
serves twice the robots), and a replica is never given up for being slow (robots wait for it
as long as it answers; a dead replica's queries end at once, a draining one answers
'overloaded'). Replicas admit every request (--max-wait-ms out of reach): admission control
has its own tests.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from fleet_helpers import RouterProcess, replica_behind
from helpers import ServerProcess, metric

from rise_serve.client.fleet import FleetConfig, FleetZenohTransport
from rise_serve.client.policy_client import PolicyClient
from rise_serve.client.rendezvous import rank
from rise_serve.client.replica_tracker import ReplicaTracker
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import TransportError
from rise_serve.protocol.wire import InferReply
from rise_serve.protocol.zenoh_config import zenoh_config

PREFIX = "rise/fleet-test"
ROBOTS_PER_REPLICA = 3
FAILOVER_BOUND_S = 15.0  # beyond queueing: failure detection and the move itself
# Generous: two replicas and six robots share this machine's two cores.
STARTUP_S = 240.0
PATIENCE_S = 300.0  # a robot never gives up on a replica that is alive, however loaded
REPLICA_FLAGS = ("--threads", "1", "--max-delay-ms", "10", "--max-wait-ms", "600000")


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    with RouterProcess(tmp_path_factory.mktemp("router")) as process:
        yield process


@pytest.fixture(scope="module")
def frames(frames_dir) -> list[RGBD]:
    """Recorded frames at half resolution (640x360, intrinsics scaled), to spare the CPU."""
    recorded = RecordedFrames(frames_dir)
    halves = []
    for index in recorded.indices[: ROBOTS_PER_REPLICA * 2]:
        frame = recorded.frame(index)
        k = frame.intrinsics
        halves.append(
            RGBD(
                color=frame.color[::2, ::2].copy(),
                depth=frame.depth[::2, ::2].copy(),
                intrinsics=Intrinsics(k.fx / 2, k.fy / 2, k.cx / 2, k.cy / 2),
                depth_scale=frame.depth_scale,
            )
        )
    return halves


@pytest.fixture
def watcher(router):
    """A session that follows the replicas' liveliness tokens, as the robots' transports do."""
    session = zenoh.open(zenoh_config("client", connect=[router.endpoint]))
    tracker = ReplicaTracker(session, PREFIX)
    yield tracker
    tracker.close()
    session.close()


class Robot(threading.Thread):
    """One robot in a closed loop: send a frame, wait for the chunk, pause briefly, again."""

    def __init__(self, robot_id: str, router: RouterProcess, frame: RGBD):
        super().__init__(name=robot_id, daemon=True)
        self.robot_id, self.frame = robot_id, frame
        # no attempt timeout short of the robot's patience: a dead replica ends its queries at once
        self.transport = FleetZenohTransport(
            PREFIX, robot_id, connect=(router.endpoint,), config=FleetConfig(attempt_timeout_s=PATIENCE_S)
        )
        self.client = PolicyClient(self.transport, robot_id, timeout=PATIENCE_S)
        self.answers: list[tuple[float, str | None]] = []  # (when answered, which replica)
        self.round_trips: list[float] = []  # seconds, of the answered calls
        self.failures: list[str] = []
        self.halt = threading.Event()

    def run(self) -> None:
        seed = 0
        while not self.halt.is_set():
            seed += 1
            try:
                result = self.client.infer(self.frame, seed=seed)
            except TransportError as exc:
                self.failures.append(f"transport: {exc}")
            else:
                if isinstance(result.reply, InferReply):
                    self.answers.append((time.monotonic(), self.transport.last_replica))
                    self.round_trips.append(result.round_trip_ms / 1e3)
                else:
                    self.failures.append(f"{result.reply.code.value}: {result.reply.message}")
            self.halt.wait(0.2)

    def answered_by(self, replica: str, after: float) -> float | None:
        """When this robot first got an answer from `replica` after `after`, if it did."""
        return next((t for t, r in list(self.answers) if t > after and r == replica), None)

    def replicas_since(self, start: float) -> set[str | None]:
        """Which replicas answered this robot from `start` on (inclusive)."""
        return {r for t, r in list(self.answers) if t >= start}

    def finish(self) -> None:
        self.halt.set()
        self.join(60)
        self.client.close()


class Fleet:
    """What a test started, stopped in teardown whatever happens: robots first, then replicas."""

    def __init__(self, router: RouterProcess, ckpt: Path, log_dir: Path):
        self.router, self.ckpt, self.log_dir = router, ckpt, log_dir
        self.robots: list[Robot] = []
        self.replicas: list[ServerProcess] = []

    def start_replicas(self, count: int) -> list[ServerProcess]:
        started = [replica_behind(self.router, self.ckpt, self.log_dir, PREFIX, *REPLICA_FLAGS) for _ in range(count)]
        self.replicas += started
        for replica in started:  # start together, so their first starts overlap
            replica.start(wait_ready=False)
        for replica in started:
            replica.wait_ready(STARTUP_S)
        return started

    def start_robots(self, robot_ids: list[str], frames: list[RGBD]) -> list[Robot]:
        for i, robot_id in enumerate(robot_ids):
            self.robots.append(Robot(robot_id, self.router, frames[i % len(frames)]))
            self.robots[-1].start()
        return self.robots

    def close(self) -> None:
        for robot in self.robots:
            robot.finish()
        for replica in self.replicas:
            replica.stop()


@pytest.fixture
def fleet(router, golden_ckpt, golden_bundle, tmp_path):
    # golden_bundle is in the session's export cache, so replicas start without exporting
    made = Fleet(router, golden_ckpt, tmp_path)
    yield made
    made.close()


def wait_until(condition: Callable[[], bool], timeout: float, what: str) -> float:
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout:
            raise AssertionError(f"not within {timeout:.0f} s: {what}")
        time.sleep(0.1)
    return time.monotonic() - start


def requests_ok(server: ServerProcess) -> float:
    return metric(server, "rise_requests_total", transport="zenoh", outcome="ok")


def robots_in_log(server: ServerProcess) -> set[str]:
    return set(re.findall(r"robot=(\S+) ok ", server.log()))


def robots_for(replicas: list[str], per_replica: int) -> list[str]:
    """Robot ids that rendezvous hashing splits evenly over `replicas`.

    Six robots on two random replica ids would all land on one of them 1 time in 32; picking
    the ids keeps "both replicas serve" deterministic. How evenly ids spread without picking
    is test_fleet_transport.py's business.
    """
    chosen: dict[str, list[str]] = {r: [] for r in replicas}
    for i in range(10_000):
        robot = f"arm-{i}"
        first = rank(robot, replicas)[0]
        if len(chosen[first]) < per_replica:
            chosen[first].append(robot)
        if all(len(ids) == per_replica for ids in chosen.values()):
            return [robot for ids in chosen.values() for robot in ids]
    raise AssertionError("no even split found")


def serve_and_stop_one(fleet: Fleet, frames: list[RGBD], watcher: ReplicaTracker, crash: bool) -> str:
    """Both replicas serve their robots; then one is stopped and its robots move within the bound.

    Returns the surviving replica's id; fleet.replicas[0] is the stopped one.
    """
    replicas = fleet.start_replicas(2)
    assert watcher.wait_for(lambda live: len(live) == 2, 30), f"tokens: {watcher.live()}"
    zids = sorted(watcher.live())
    robots = fleet.start_robots(robots_for(zids, ROBOTS_PER_REPLICA), frames)

    # ---- both replicas serve, each exactly the robots that rendezvous hashing gives it
    wait_until(lambda: all(len(r.answers) >= 3 for r in robots), PATIENCE_S, "three answers per robot")
    home = {robot.robot_id: rank(robot.robot_id, zids)[0] for robot in robots}
    for robot in robots:
        assert robot.replicas_since(0) == {home[robot.robot_id]}, (robot.robot_id, robot.answers)
    by_log = [robots_in_log(replica) for replica in replicas]
    assert all(by_log), f"both replicas must serve: {by_log}"
    assert all(requests_ok(replica) >= ROBOTS_PER_REPLICA * 3 for replica in replicas)
    # which process is which replica id: the one whose log shows that replica's robots
    (kept,) = [z for z in zids if by_log[1] == {r for r, h in home.items() if h == z}]
    assert by_log[0] == {r for r, h in home.items() if h != kept}
    victim = replicas[0]

    # ---- stop one; every robot is answered by the survivor within the bound
    bound = failover_bound(robots)
    stopped_at = time.monotonic()
    if crash:
        victim.kill()
    else:
        assert victim.stop() == 0, victim.log()
    wait_until(
        lambda: all(r.answered_by(kept, stopped_at) is not None for r in robots),
        bound,
        "every robot answered by the surviving replica",
    )
    moved_at = {r.robot_id: r.answered_by(kept, stopped_at) for r in robots}
    worst = max(moved_at.values()) - stopped_at
    print(
        f"\n{'crash' if crash else 'drain'}: every robot answered by the survivor {worst:.2f} s after the stop "
        f"(bound {bound:.1f} s)"
    )
    assert watcher.wait_for(lambda live: live == {kept}, 15), "the stopped replica's token is gone"
    wait_until(lambda: all(len(r.answers) >= 2 for r in robots), bound, "robots keep going")
    for robot in robots:
        assert robot.failures == [], (robot.robot_id, robot.failures)
        if home[robot.robot_id] == kept:
            assert robot.replicas_since(0) == {kept}, f"{robot.robot_id} was not on the stopped replica and stays"
        else:
            assert robot.replicas_since(moved_at[robot.robot_id]) == {kept}, robot.answers
    return kept


def failover_bound(robots: list[Robot]) -> float:
    """FAILOVER_BOUND_S plus twice the slowest answer so far: the survivor serves twice the robots."""
    return FAILOVER_BOUND_S + 2 * max(t for robot in robots for t in robot.round_trips)


def test_drained_replica_hands_its_robots_over(fleet, frames, watcher):
    serve_and_stop_one(fleet, frames, watcher, crash=False)
    drained = fleet.replicas[0].log()
    assert "draining" in drained and "stopped" in drained


def test_crashed_replica_is_replaced_and_a_new_one_takes_only_its_share(fleet, frames, watcher):
    kept = serve_and_stop_one(fleet, frames, watcher, crash=True)
    assert fleet.replicas[0].process.returncode == -9

    # ---- a new replica joins under the same prefix: it takes the robots that now rank it first
    fleet.start_replicas(1)
    assert watcher.wait_for(lambda live: len(live) == 2, 30)
    (new,) = watcher.live() - {kept}
    bound = failover_bound(fleet.robots)
    appeared = time.monotonic()
    wait_until(
        lambda: all(r.answered_by(rank(r.robot_id, [kept, new])[0], appeared) for r in fleet.robots),
        bound,
        "every robot answered by its replica after the join",
    )
    moved = sum(rank(r.robot_id, [kept, new])[0] == new for r in fleet.robots)
    print(f"join: {moved} of {len(fleet.robots)} robots moved to the new replica")
    for robot in fleet.robots:
        home = rank(robot.robot_id, [kept, new])[0]
        assert robot.failures == [], (robot.robot_id, robot.failures)
        assert robot.replicas_since(robot.answered_by(home, appeared)) == {home}, robot.answers


def test_rise_load_through_a_router_loads_every_replica(fleet, frames_dir, watcher, tmp_path):
    from rise_serve.client.loadtest.cli import main as rise_load
    from rise_serve.client.loadtest.runner import robot_name

    replicas = fleet.start_replicas(2)
    assert watcher.wait_for(lambda live: len(live) == 2, 30)
    report = tmp_path / "load.json"
    robots = 6
    args = ["--frames", str(frames_dir), "--max-frames", "1", "--transport", "fleet", "--server",
            fleet.router.endpoint, "--robots", str(robots), "--hz", "1", "--duration", "3", "--warmup", "0",
            "--timeout", "60", "--quiet", "--report", str(report)]  # fmt: skip
    assert rise_load(args) == 0
    served = [metric(replica, "rise_requests_total", transport="zenoh", outcome="ok") for replica in replicas]
    # each robot on its rendezvous replica, as FleetZenohTransport routes it: both replicas work
    ranked = [rank(robot_name(i), sorted(watcher.live()))[0] for i in range(robots)]
    assert len(set(ranked)) == 2, "these robot ids spread over both replicas"
    assert all(n > 0 for n in served), served


def test_a_replica_cut_off_from_its_router_is_not_ready_until_it_reconnects(golden_ckpt, golden_bundle, tmp_path):
    import httpx

    router = RouterProcess(tmp_path).start()
    replica = replica_behind(router, golden_ckpt, tmp_path, PREFIX, *REPLICA_FLAGS)
    try:
        replica.start()
        assert httpx.get(f"{replica.url}/readyz", timeout=10).status_code == 200
        router.stop()  # robots reach a client-mode replica only through the router
        wait_until(lambda: httpx.get(f"{replica.url}/readyz", timeout=10).status_code == 503, 30, "503")
        body = httpx.get(f"{replica.url}/readyz", timeout=10).json()
        assert body["state"] == "unreachable" and router.endpoint in body["reason"], body
        router.start()  # the same port: zenoh reconnects by itself
        wait_until(lambda: httpx.get(f"{replica.url}/readyz", timeout=10).status_code == 200, 60, "ready again")
    finally:
        replica.stop()
        router.stop()
