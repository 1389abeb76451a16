"""FleetZenohTransport's routing rules, over real zenoh sessions and a real router.

The replicas here are stand-ins (a session with a replica's keys and liveliness token) so
each rule can be provoked on purpose: a replica that answers, one that is full, one that
holds a query and never answers, one whose session ends mid-request. test_fleet.py runs
the same transport against real rise-serve processes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import msgpack
import pytest
import zenoh
from helpers import free_port

from rise_serve.client.fleet import FleetConfig, FleetZenohTransport
from rise_serve.client.rendezvous import rank
from rise_serve.client.replica_tracker import ReplicaTracker
from rise_serve.protocol.transport import TransportError
from rise_serve.protocol.wire import ErrorCode, ErrorReply, decode_reply, encode_error
from rise_serve.protocol.zenoh_config import zenoh_config

PREFIX = "rise/fleet-unit"


class StubReplica:
    """One replica's Zenoh face: its own session, its keys, the shared keys and its token."""

    def __init__(self, router: str, behaviour: str = "answer", announce: bool = True, prefix: str = PREFIX):
        self.session = zenoh.open(zenoh_config("client", connect=[router]))
        self.zid = str(self.session.zid())
        self.behaviour = behaviour  # "answer" | "overloaded" | "silent"
        self.calls = 0
        self.held: list[zenoh.Query] = []
        self.received = threading.Event()
        keys = [f"{prefix}/replica/{self.zid}/infer", f"{prefix}/replica/{self.zid}/metadata", f"{prefix}/infer"]
        self.queryables = [self.session.declare_queryable(k, self._handler(k)) for k in keys]
        self.token = self.session.liveliness().declare_token(f"{prefix}/alive/{self.zid}") if announce else None

    def _handler(self, key: str):
        def on_query(query: zenoh.Query) -> None:
            self.calls += 1
            self.received.set()
            if self.behaviour == "silent":
                self.held.append(query)  # kept open: the querier waits for its timeout
                return
            if self.behaviour == "overloaded":
                query.reply_err(encode_error(ErrorReply(ErrorCode.OVERLOADED, "queue full")))
            else:
                query.reply(key, msgpack.packb({"v": 1, "type": "stub", "replica": self.zid}))
            query.drop()

        return on_query

    def withdraw(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()


def announced(session: zenoh.Session, *replicas: StubReplica) -> None:
    """Wait until the router knows the replicas' tokens (a declaration is sent, not awaited)."""
    wanted = {f"{PREFIX}/alive/{r.zid}" for r in replicas}
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        seen = {str(r.ok.key_expr) for r in session.liveliness().get(f"{PREFIX}/alive/*", timeout=2) if r.ok}
        if wanted <= seen:
            return
        time.sleep(0.05)
    raise AssertionError(f"tokens {wanted} never reached the router")


def served_by(body: bytes) -> str:
    return msgpack.unpackb(body)["replica"]


@pytest.fixture(scope="module")
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config("router", listen=[endpoint]))
    yield endpoint
    session.close()


@pytest.fixture
def stubs(router):
    made: list[StubReplica] = []

    def make(behaviour: str = "answer", announce: bool = True) -> StubReplica:
        made.append(StubReplica(router, behaviour, announce))
        return made[-1]

    yield make
    for stub in made:
        stub.close()


@pytest.fixture
def client_session(router):
    session = zenoh.open(zenoh_config("client", connect=[router]))
    yield session
    session.close()


def robot_preferring(replica: str, live: list[str], prefix: str = "robot") -> str:
    """The first robot id that rendezvous hashing sends to `replica` among `live`."""
    return next(f"{prefix}-{i}" for i in range(10_000) if rank(f"{prefix}-{i}", live)[0] == replica)


# ---------------------------------------------------------------- rendezvous hashing


def test_rendezvous_spreads_robots_and_moves_only_those_of_a_changed_replica():
    replicas = [f"{i:032x}" for i in (0xA1, 0xB2, 0xC3, 0xD4)]
    robots = [f"arm-{i}" for i in range(4000)]
    first = {robot: rank(robot, replicas)[0] for robot in robots}
    counts = {r: sum(1 for choice in first.values() if choice == r) for r in replicas}
    assert all(800 <= n <= 1200 for n in counts.values()), counts  # 1000 each, +-20 %

    survivors = replicas[1:]
    after = {robot: rank(robot, survivors)[0] for robot in robots}
    moved = {robot for robot in robots if after[robot] != first[robot]}
    assert moved == {robot for robot in robots if first[robot] == replicas[0]}, "only the dead replica's robots move"
    # and each of them moves to its own second choice, so they spread over the survivors too
    assert all(after[robot] == rank(robot, replicas)[1] for robot in moved)
    assert len({after[robot] for robot in moved}) == 3

    grown = [*replicas, f"{0xE5:032x}"]
    joined = {robot for robot in robots if rank(robot, grown)[0] != first[robot]}
    assert all(rank(robot, grown)[0] == grown[-1] for robot in joined), "a new replica only takes robots"
    assert 600 <= len(joined) <= 1000  # about a fifth of 4000


def test_rendezvous_is_the_same_in_every_process():
    # str hashes are salted per process; the ranking must not be, or two robots' processes disagree
    code = "from rise_serve.client.rendezvous import rank; print(rank('arm-7', ['a', 'b', 'c', 'd', 'e']))"
    outputs = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "PYTHONHASHSEED": seed}
        ).stdout
        for seed in ("1", "2", "3")
    }
    assert outputs == {str(rank("arm-7", ["a", "b", "c", "d", "e"])) + "\n"}


# ---------------------------------------------------------------- tracking replicas


def test_tracker_follows_liveliness_tokens(stubs, client_session):
    a, b = stubs(), stubs()
    announced(client_session, a, b)
    tracker = ReplicaTracker(client_session, PREFIX)
    try:
        assert tracker.live() == {a.zid, b.zid}, "the constructor asks for the current tokens"
        a.withdraw()  # what a draining replica does
        assert tracker.wait_for(lambda live: live == {b.zid}, 5)
        b.close()  # what a dead replica's session does
        assert tracker.wait_for(lambda live: not live, 5)
        c = stubs()
        assert tracker.wait_for(lambda live: live == {c.zid}, 5)
    finally:
        tracker.close()


def two_replicas_tracked(stubs, session, quarantine_s: float):
    """Two announced stand-ins, a tracker over them, and a robot that prefers the first."""
    a, b = stubs(), stubs()
    announced(session, a, b)
    return a, b, ReplicaTracker(session, PREFIX, quarantine_s=quarantine_s), robot_preferring(a.zid, [a.zid, b.zid])


def test_tracker_puts_a_suspect_last_until_its_quarantine_ends(stubs, client_session):
    a, b, tracker, robot = two_replicas_tracked(stubs, client_session, quarantine_s=0.5)
    try:
        assert tracker.ranking(robot) == [a.zid, b.zid]
        tracker.suspect(a.zid)
        assert tracker.ranking(robot) == [b.zid, a.zid], "a suspect is tried last, not dropped"
        time.sleep(0.6)
        assert tracker.ranking(robot) == [a.zid, b.zid]
    finally:
        tracker.close()


def test_a_replica_failing_in_a_row_is_quarantined_longer_and_an_answer_clears_it(stubs, client_session):
    a, b, tracker, robot = two_replicas_tracked(stubs, client_session, quarantine_s=0.4)
    try:
        tracker.suspect(a.zid)
        tracker.suspect(a.zid)  # a second failure in a row: 0.8 s, not 0.4 (a replica that holds
        time.sleep(0.55)  # its token and never answers cost a turn every quarantine_s)
        assert tracker.ranking(robot) == [b.zid, a.zid], "still quarantined after one quarantine_s"
        tracker.answered(a.zid)  # it served a request (last in a ranking still gets one)
        assert tracker.ranking(robot) == [a.zid, b.zid]
        tracker.suspect(a.zid)  # its next failure starts again from one quarantine_s
        time.sleep(0.55)
        assert tracker.ranking(robot) == [a.zid, b.zid]
    finally:
        tracker.close()


def test_a_query_nothing_answers_says_it_ended_early(client_session):
    from rise_serve.protocol.transport import ZenohTransport

    transport = ZenohTransport("rise/nobody-here", session=client_session, explain_silence=False)
    with pytest.raises(TransportError) as caught:
        transport.infer(b"frame", 20.0)
    # no queryable matched, so the query ends at once: "within 20.0 s" would send one looking for a wait
    assert "the query ended after" in str(caught.value) and "20.0 s" not in str(caught.value)
    assert "rise-serve answers here under" not in str(caught.value)


# ---------------------------------------------------------------- routing and failover


def test_each_robot_goes_to_its_rendezvous_replica(stubs, client_session):
    replicas = [stubs() for _ in range(3)]
    announced(client_session, *replicas)
    tracker = ReplicaTracker(client_session, PREFIX)
    live = [r.zid for r in replicas]
    robots = {f"arm-{i}": FleetZenohTransport(PREFIX, f"arm-{i}", tracker=tracker) for i in range(24)}
    try:
        for robot, transport in robots.items():
            for _ in range(2):  # and it stays there
                assert served_by(transport.infer(b"frame", 5)) == rank(robot, live)[0]
            assert transport.last_replica == rank(robot, live)[0] and transport.failovers == 0
            assert served_by(transport.metadata(5)) == rank(robot, live)[0]
        assert all(r.calls > 0 for r in replicas), "24 robots reach all 3 replicas"
        assert sum(r.calls for r in replicas) == 24 * 3, "each request reaches exactly one replica"
    finally:
        for transport in robots.values():
            transport.close()
        tracker.close()


def test_a_replica_that_dies_mid_request_is_replaced_at_once(stubs, client_session):
    a, b = stubs("silent"), stubs()
    announced(client_session, a, b)
    robot = robot_preferring(a.zid, [a.zid, b.zid])
    transport = FleetZenohTransport(PREFIX, robot, session=client_session, config=FleetConfig(attempt_timeout_s=20))
    try:
        threading.Thread(target=lambda: a.received.wait(10) and a.close(), daemon=True).start()
        start = time.monotonic()
        body = transport.infer(b"frame", 30)
        elapsed = time.monotonic() - start
        assert served_by(body) == b.zid and transport.last_replica == b.zid
        # the router ends the queries of a closed session: no waiting for the 20 s attempt timeout
        assert elapsed < 10, elapsed
        assert transport.failovers == 1
    finally:
        transport.close()


def test_a_silent_replica_costs_one_attempt_timeout_then_is_avoided(stubs, client_session):
    a, b = stubs("silent"), stubs()
    announced(client_session, a, b)
    robot = robot_preferring(a.zid, [a.zid, b.zid])
    config = FleetConfig(attempt_timeout_s=1.0, quarantine_s=30)
    transport = FleetZenohTransport(PREFIX, robot, session=client_session, config=config)
    try:
        start = time.monotonic()
        assert served_by(transport.infer(b"frame", 10)) == b.zid
        assert time.monotonic() - start >= 0.9, "the silent replica had its attempt_timeout_s first"
        assert served_by(transport.infer(b"frame", 10)) == b.zid
        assert a.calls == 1 and transport.failovers == 1, "the quarantined replica is not tried first again"
    finally:
        transport.close()


def test_overloaded_spills_to_the_next_replica(stubs, client_session):
    full, free = stubs("overloaded"), stubs()
    announced(client_session, full, free)
    robot = robot_preferring(full.zid, [full.zid, free.zid])
    transport = FleetZenohTransport(PREFIX, robot, session=client_session)
    try:
        assert served_by(transport.infer(b"frame", 5)) == free.zid
        assert full.calls == 1 and transport.failovers == 1
        free.behaviour = "overloaded"
        reply = decode_reply(transport.infer(b"frame", 5))
        assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.OVERLOADED, "all full: the error comes back"
    finally:
        transport.close()


def test_shared_key_fallback_and_clear_failure(stubs, client_session):
    transport = FleetZenohTransport(PREFIX, "arm-0", session=client_session, config=FleetConfig(discovery_timeout_s=1))
    try:
        start = time.monotonic()
        with pytest.raises(TransportError, match="no rise-serve replica answered"):
            transport.infer(b"frame", 5)
        assert time.monotonic() - start < 4, "nothing to ask: fail fast, not at the timeout"
        quiet = stubs(announce=False)  # e.g. a replica still warming up, or an older server
        deadline = time.monotonic() + 10
        while not list(client_session.get(f"{PREFIX}/infer", timeout=2)) and time.monotonic() < deadline:
            time.sleep(0.05)  # until the router knows the new queryable
        assert served_by(transport.infer(b"frame", 5)) == quiet.zid
        assert transport.last_replica is None
    finally:
        transport.close()


def test_concurrent_calls_on_one_transport(stubs, client_session):
    a, b = stubs(), stubs()
    announced(client_session, a, b)
    transport = FleetZenohTransport(PREFIX, "arm-busy", session=client_session)
    try:
        with ThreadPoolExecutor(8) as pool:
            served = list(pool.map(lambda _: served_by(transport.infer(b"frame", 10)), range(80)))
        assert set(served) == {rank("arm-busy", [a.zid, b.zid])[0]}
        assert a.calls + b.calls == 80
    finally:
        transport.close()


def test_config_is_validated():
    for bad in ({"attempt_timeout_s": 0}, {"quarantine_s": -1}, {"discovery_timeout_s": 0}):
        with pytest.raises(ValueError):
            FleetConfig(**bad)
    with pytest.raises(ValueError, match="robot_id"):
        FleetZenohTransport(PREFIX, "", session=object())  # type: ignore[arg-type]


def test_no_router_is_a_transport_error():
    with pytest.raises(TransportError, match="cannot open a zenoh session"):
        FleetZenohTransport(PREFIX, "arm-0", connect=(f"tcp/127.0.0.1:{free_port()}",))
