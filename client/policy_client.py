"""Typed request/response calls over a transport: frame in, action chunk (or error) out."""

from __future__ import annotations

import itertools
import os
import time
from dataclasses import dataclass
from typing import cast

import numpy as np

from ..protocol.frames import RGBD
from ..protocol.transport import RequestHints, StreamingTransport, Transport
from ..protocol.wire import (
    ErrorCode,
    ErrorReply,
    InferReply,
    InferRequest,
    ModelMetadata,
    ProtocolError,
    decode_metadata,
    decode_reply,
    encode_request_body,
)


@dataclass(frozen=True)
class Result:
    """One round trip: the server's reply and how long the whole call took on this side."""

    reply: InferReply | ErrorReply
    round_trip_ms: float
    request_id: str


class PolicyClient:
    """Synchronous calls; thread-safe when the transport is (both shipped transports are)."""

    def __init__(
        self,
        transport: Transport,
        robot_id: str,
        color_encoding: str = "raw",
        depth_encoding: str = "raw",
        timeout: float = 5.0,
    ):
        self.transport, self.robot_id, self.timeout = transport, robot_id, timeout
        # a Protocol isinstance costs ~3 us; the transport does not change per request
        self._streams = isinstance(transport, StreamingTransport)
        self.color_encoding, self.depth_encoding = color_encoding, depth_encoding
        self._ids = itertools.count()
        self._prefix = f"{robot_id}-{os.getpid()}-{int(time.time() * 1e3) % 100000}"

    def next_request_id(self) -> str:
        return f"{self._prefix}-{next(self._ids)}"

    def infer(
        self, frame: RGBD, seed: int | None = None, noise: np.ndarray | None = None, deadline_ms: float | None = None
    ) -> Result:
        request = InferRequest(
            request_id=self.next_request_id(),
            robot_id=self.robot_id,
            frame=frame,
            seed=seed,
            noise=noise,
            deadline_ms=deadline_ms,
        )
        start = time.perf_counter()
        body = encode_request_body(request, self.color_encoding, self.depth_encoding)
        hints = RequestHints(request.request_id, request.robot_id, deadline_ms)
        if self._streams:
            answer = cast(StreamingTransport, self.transport).infer_body(body, self.timeout, hints)
        else:
            answer = self.transport.infer(body.join(), self.timeout, hints)
        reply = decode_reply(answer)
        if isinstance(reply, InferReply) and reply.chunk.request_id != request.request_id:
            # a chunk for another request (a proxy or server that mixed replies up) answers nothing here
            raise ProtocolError(
                ErrorCode.BAD_REQUEST,
                f"the reply answers request {reply.chunk.request_id!r}, not {request.request_id!r}",
                request.request_id,
            )
        return Result(reply=reply, round_trip_ms=(time.perf_counter() - start) * 1e3, request_id=request.request_id)

    def metadata(self) -> ModelMetadata:
        return decode_metadata(self.transport.metadata(self.timeout))

    def close(self) -> None:
        self.transport.close()
