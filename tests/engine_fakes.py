"""A pipeline stand-in for engine unit tests: instant, or held at a gate the test opens.

Only the pipeline is faked (the brief allows it for engine unit tests): requests go through
the real wire codec and the real engine, planner and service times.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import msgpack
import numpy as np

from rise_serve.model.config import ProcessingConfig, RiseConfig
from rise_serve.model.inference import BatchOutput, Chunk, StageTimes
from rise_serve.model.policy import EmptyCloudError
from rise_serve.model.preprocess import Cloud
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.wire import InferRequest, RequestEnvelope, encode_request, parse_request
from rise_serve.server.config import EngineConfig
from rise_serve.server.engine import Engine
from rise_serve.server.metrics import ServerMetrics


class Gate:
    """Blocks callers until opened; counts who is waiting."""

    def __init__(self, open_: bool = True):
        self._event = threading.Event()
        self.waiting = 0
        self._lock = threading.Lock()
        if open_:
            self._event.set()

    def open(self) -> None:
        self._event.set()

    def close(self) -> None:
        self._event.clear()

    def pass_(self) -> None:
        with self._lock:
            self.waiting += 1
        try:
            if not self._event.wait(30):
                raise TimeoutError("the test never opened the gate")
        finally:
            with self._lock:
                self.waiting -= 1


class FakePipeline:
    """Implements the engine's Pipeline interface; records every batch it runs."""

    exclusive_differs = False
    setup_per_batch_size = False

    def __init__(self) -> None:
        self.config = RiseConfig()
        self.processing = ProcessingConfig()
        self.run_gate = Gate()
        self.prepare_gate = Gate()
        self.batches: list[list[int]] = []  # the tag of each frame (envelope()), per batch
        self.exclusive: list[bool] = []  # per batch: did the engine say nothing else waited behind it
        self.fail_run = False
        self.empty = False

    def prepare(self, frame: RGBD | np.ndarray) -> Cloud:
        self.prepare_gate.pass_()
        if self.empty:
            raise EmptyCloudError("no points inside the workspace")
        tag = float(frame.depth_scale) if isinstance(frame, RGBD) else 0.0
        return Cloud(feats=np.full((1, 6), tag, np.float32), coords=np.zeros((1, 3), np.int32))

    def run(self, clouds: Sequence[Cloud], noise: np.ndarray, exclusive: bool = False) -> BatchOutput:
        self.run_gate.pass_()
        self.exclusive.append(exclusive)
        self.batches.append([round(float(c.feats[0, 0]) * 1000) for c in clouds])
        if self.fail_run:
            raise RuntimeError("\x1b[1;31m[Open3D Error] /root/Open3D/cpp/open3d/x.cpp:1: boom\x1b[0;m")
        chunks = tuple(
            Chunk(actions=np.zeros((20, 10), np.float32), actions_normalized=np.zeros((20, 10), np.float32),
                  num_tokens=1)
            for _ in clouds
        )  # fmt: skip
        return BatchOutput(chunks=chunks, times=StageTimes())


def envelope(tag: int, deadline_ms: float | None = None, size: int = 8, damaged: bool = False) -> RequestEnvelope:
    """A real parsed request; its depth_scale carries `tag` (as tag / 1000) to tell batches apart.

    damaged: its depth is a PNG whose header is intact and whose pixel data is cut off, which
    parsing accepts and only decoding finds out.
    """
    frame = RGBD(
        color=np.zeros((size, size, 3), np.uint8),
        depth=np.full((size, size), 500, np.uint16),
        intrinsics=Intrinsics(10.0, 10.0, size / 2, size / 2),
        depth_scale=tag / 1000,
    )
    request = InferRequest(f"req-{tag}", "robot", frame, seed=tag, deadline_ms=deadline_ms)
    if not damaged:
        return parse_request(encode_request(request))
    message = msgpack.unpackb(encode_request(request, depth_encoding="png"))
    message["depth"]["data"] = message["depth"]["data"][:40]  # signature + IHDR + a few bytes
    return parse_request(msgpack.packb(message, use_bin_type=True))


def make_engine(pipeline: FakePipeline, warm: bool = True, **config) -> Engine:
    engine_config = EngineConfig(**{"max_wait_ms": 600_000.0, **config})
    engine = Engine(pipeline, engine_config, ServerMetrics.create(engine_config.max_batch))
    engine.start()
    if warm:
        engine.warm_up([np.zeros((4, 6), np.float32)] * 2)
        pipeline.batches.clear()
        pipeline.exclusive.clear()
    return engine
