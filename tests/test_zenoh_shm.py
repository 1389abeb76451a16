"""Frame-sized Zenoh payloads go from shared memory, arrive intact, and fall back to bytes when they must.

Real zenoh sessions on 127.0.0.1: a queryable that answers with the digest of what it received.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import zenoh
from helpers import free_port

from rise_serve.client.fleet import FleetZenohTransport
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.request_body import RequestBody
from rise_serve.protocol.transport import StreamingTransport, ZenohTransport, zenoh_shm
from rise_serve.protocol.transport.zenoh_shm import MIN_PAYLOAD_BYTES, SharedMemoryPool, process_pool
from rise_serve.protocol.wire import InferRequest, encode_request_body
from rise_serve.protocol.zenoh_config import zenoh_config

PREFIX = "rise/shm-unit"


@pytest.fixture(scope="module")
def digest_peer():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config("peer", listen=[endpoint]))

    def answer(query: zenoh.Query) -> None:
        try:
            received = query.payload.to_bytes() if query.payload is not None else b""
            query.reply(query.key_expr, hashlib.sha256(received).digest())
        finally:
            query.drop()

    queryable = session.declare_queryable(f"{PREFIX}/infer", answer, complete=True)
    yield endpoint
    queryable.undeclare()
    session.close()


@pytest.fixture
def pool(monkeypatch) -> SharedMemoryPool:
    """The process's pool, fresh for this test: the one earlier tests used may still hold frames
    they sent to servers they have since stopped (a full pool rightly sends bytes instead)."""
    fresh = SharedMemoryPool()
    monkeypatch.setattr(zenoh_shm, "_pool", fresh)
    assert process_pool() is fresh
    return fresh


def frame_sized(size: int, seed: int) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes()


def test_frame_sized_payloads_go_from_shared_memory_and_arrive_intact(digest_peer, pool):
    transport = ZenohTransport(PREFIX, (digest_peer,))
    try:
        for i, size in enumerate((4_608_123, MIN_PAYLOAD_BYTES, 2_000_001)):
            payload, before = frame_sized(size, i), pool.written
            assert transport.infer(payload, 10) == hashlib.sha256(payload).digest()
            assert pool.written == before + 1  # this one went from shared memory
        small, before = frame_sized(MIN_PAYLOAD_BYTES - 1, 9), pool.written
        assert transport.infer(small, 10) == hashlib.sha256(small).digest()
        assert pool.written == before  # small payloads go as bytes
    finally:
        transport.close()


def request_body(height: int, width: int) -> RequestBody:
    rng = np.random.default_rng(height)
    frame = RGBD(
        color=rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        depth=rng.integers(0, 4000, (height, width), dtype=np.uint16),
        intrinsics=Intrinsics(500.0, 500.0, width / 2, height / 2),
        depth_scale=0.001,
    )
    return encode_request_body(InferRequest(f"r-{height}", "robot", frame, seed=1))


@pytest.mark.parametrize("shared_memory", [True, False])
def test_a_request_body_arrives_as_its_joined_bytes(digest_peer, pool, shared_memory):
    """Written piece by piece into shared memory (or joined without it): the server gets the message."""
    transport = ZenohTransport(PREFIX, (digest_peer,), shared_memory=shared_memory)
    try:
        assert isinstance(transport, StreamingTransport)
        for height, width, large in ((720, 1280, True), (100, 160, False)):
            body, before = request_body(height, width), pool.written
            assert transport.infer_body(body, 10) == hashlib.sha256(body.join()).digest()
            assert pool.written == before + (1 if large and shared_memory else 0)
    finally:
        transport.close()


def test_a_fleet_sends_request_bodies_through_its_routes(digest_peer, pool):
    """No replica announced: the fleet asks the shared key, from shared memory, like ZenohTransport."""
    fleet = FleetZenohTransport(PREFIX, "arm-0", connect=(digest_peer,))
    try:
        body, before = request_body(720, 1280), pool.written
        assert fleet.infer_body(body, 10) == hashlib.sha256(body.join()).digest()
        assert pool.written == before + 1
    finally:
        fleet.close()


def test_shared_memory_can_be_turned_off(digest_peer, pool):
    transport = ZenohTransport(PREFIX, (digest_peer,), shared_memory=False)
    try:
        payload, before = frame_sized(3_000_000, 4), pool.written
        assert transport.infer(payload, 10) == hashlib.sha256(payload).digest()
        assert pool.written == before
    finally:
        transport.close()


def test_a_full_pool_hands_back_the_bytes_and_recovers_once_buffers_are_released():
    pool = SharedMemoryPool(pool_bytes=16 << 20)
    size = 3_000_000  # at most 4 MiB each (pool / IN_FLIGHT): five fit in 16 MiB
    held = []
    for i in range(20):
        sent = pool.payload(frame_sized(size, i))
        if not isinstance(sent, zenoh.ZBytes):
            break
        held.append(sent)  # never sent, so never released: frames still in flight
    assert 1 <= len(held) < 20 and pool.fell_back == 1
    data = frame_sized(size, 99)
    assert pool.payload(data) is data  # full: the very bytes, sent as before
    assert held[0].to_bytes() == frame_sized(size, 0)  # what was written is what would be sent
    held.clear()  # the frames' buffers are released
    assert isinstance(pool.payload(data), zenoh.ZBytes)  # collected and used again


def test_payloads_too_big_for_the_pool_go_as_bytes():
    pool = SharedMemoryPool(pool_bytes=8 << 20)
    data = frame_sized((8 << 20) // 4 + 1, 5)
    assert pool.payload(data) is data and pool.written == 0 and pool.fell_back == 0
