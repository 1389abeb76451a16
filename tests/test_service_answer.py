"""A chunk's reply goes to its transport before the server accounts for it (metrics, robot log, log line).

The real engine and service with the pipeline faked (engine unit tests may); the accounting is
held back by a logging handler that waits on the request's "ok" line, so a reply that waited
for its accounting would not arrive until the handler is released.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import TimeoutError as FutureTimeout

import numpy as np
import pytest
from engine_fakes import FakePipeline, Gate, make_engine

from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.wire import InferReply, InferRequest, ModelMetadata, decode_reply, encode_request
from rise_serve.server.metrics import ServerMetrics
from rise_serve.server.robot_log import RobotLog
from rise_serve.server.service import InferenceService


class _HoldOkLines(logging.Handler):
    """Blocks the thread that logs a request's "ok" line until the gate opens."""

    def __init__(self, gate: Gate) -> None:
        super().__init__(logging.INFO)
        self.gate, self.seen = gate, threading.Event()

    def emit(self, record: logging.LogRecord) -> None:
        if " ok batch=" in record.getMessage():
            self.seen.set()
            self.gate.pass_()


def _metadata() -> ModelMetadata:
    return ModelMetadata("m-1", "fake", True, 20, 10, ("x",) * 10, "camera", {}, {}, {}, {})


def _request() -> bytes:
    frame = RGBD(
        color=np.zeros((8, 8, 3), np.uint8),
        depth=np.full((8, 8), 500, np.uint16),
        intrinsics=Intrinsics(10.0, 10.0, 4.0, 4.0),
        depth_scale=0.001,
    )
    return encode_request(InferRequest("req-7", "robot-a", frame, seed=7))


@pytest.fixture
def held_accounting():
    gate = Gate(open_=False)
    handler = _HoldOkLines(gate)
    server_log = logging.getLogger("rise_serve.server")
    level = server_log.level
    server_log.addHandler(handler)
    server_log.setLevel(logging.INFO)
    yield handler
    gate.open()
    server_log.removeHandler(handler)
    server_log.setLevel(level)


def test_the_reply_is_out_before_its_accounting(held_accounting):
    pipeline = FakePipeline()
    engine = make_engine(pipeline)
    metrics, robots = ServerMetrics.create(8), RobotLog(keep_views=False)
    service = InferenceService(metrics, robots=robots)
    service.attach(engine, _metadata())
    try:
        done = service.infer(_request(), None, "zenoh")
        outcome = done.result(10)  # with the accounting first, this waits on the held log line
        reply = decode_reply(outcome.body)
        assert isinstance(reply, InferReply) and reply.chunk.request_id == "req-7"
        assert held_accounting.seen.wait(10)
        deadline = time.monotonic() + 10
        while held_accounting.gate.waiting != 1 and time.monotonic() < deadline:
            time.sleep(0.005)  # the handler flags the line, then waits at the gate
        assert held_accounting.gate.waiting == 1  # the accounting is still held in its log line
        held_accounting.gate.open()
        ok = {"transport": "zenoh", "outcome": "ok"}
        assert metrics.registry.get_sample_value("rise_requests_total", ok) == 1.0
        last = robots.get("robot-a")
        assert last is not None and last.request_id == "req-7" and last.requests == 1
    finally:
        held_accounting.gate.open()
        engine.shutdown(5)


def test_the_held_line_holds_the_thread_that_completes_replies(held_accounting):
    """The hold is real: the thread that logs the line is the one that completes the reply."""
    pipeline = FakePipeline()
    engine = make_engine(pipeline)
    service = InferenceService(ServerMetrics.create(8), robots=RobotLog(keep_views=False))
    service.attach(engine, _metadata())
    try:
        done = service.infer(_request(), None, "zenoh")
        done.result(10)
        assert held_accounting.seen.wait(10)
        second = service.infer(_request(), None, "zenoh")  # the engine thread is held in the first's line
        with pytest.raises(FutureTimeout):
            second.result(0.3)
        held_accounting.gate.open()
        assert isinstance(decode_reply(second.result(10).body), InferReply)
    finally:
        held_accounting.gate.open()
        engine.shutdown(5)
