"""Transport-independent request handling: size cap, auth, decode, engine, encode, metrics, logs.

Both transports hand raw bytes and the caller's token to `InferenceService.infer` and get back
a future of `Outcome`: the encoded reply (a chunk or a structured error) and its error code.
"""

from __future__ import annotations

import hmac
import logging
import time
from concurrent.futures import Future
from dataclasses import dataclass, replace

from ..model.postprocess import ACTION_LAYOUT
from ..protocol.wire import (
    ActionChunk,
    ErrorCode,
    ErrorReply,
    InferReply,
    ModelMetadata,
    ProtocolError,
    chunk_fields,
    decode_request,
    encode_error,
    encode_metadata,
    encode_reply,
)
from .engine import Engine, EngineResult
from .metrics import STAGES, ServerMetrics

log = logging.getLogger("rise_serve.server")


@dataclass(frozen=True)
class Outcome:
    body: bytes
    error: ErrorCode | None = None  # None: a chunk


class InferenceService:
    def __init__(
        self,
        engine: Engine,
        metadata: ModelMetadata,
        metrics: ServerMetrics,
        token: str | None = None,
        max_payload_bytes: int = 16 << 20,
    ):
        self.engine, self.metadata, self.metrics = engine, metadata, metrics
        self._token = token.encode() if token else None
        self.max_payload_bytes = max_payload_bytes
        self._metadata_body = encode_metadata(metadata)
        metrics.model_info.labels(metadata.model_id, metadata.model_name, str(metadata.untrained).lower()).set(1)

    # ------------------------------------------------------------ checks
    def authorized(self, token: str | bytes | None) -> bool:
        if self._token is None:
            return True
        if token is None:
            return False
        given = token.encode() if isinstance(token, str) else token
        return hmac.compare_digest(given, self._token)  # constant time

    @staticmethod
    def unauthorized_reason(token: str | bytes | None) -> str:
        # the Python fix first: most callers are RiseClient or rise-load, not hand-written requests
        fix = (
            "pass the server's token: ClientConfig(token=...) in Python, --token (or $RISE_SERVE_TOKEN) for "
            "rise-load; on the wire, 'Authorization: Bearer <token>' (HTTP) or the query attachment (Zenoh)"
        )
        return f"missing access token: {fix}" if token is None else f"wrong access token: {fix}"

    def metadata_body(self, token: str | bytes | None) -> Outcome:
        if not self.authorized(token):
            return self._error(ErrorCode.UNAUTHORIZED, self.unauthorized_reason(token), None, "metadata")
        return Outcome(self._metadata_body)

    def too_large(self, transport: str, size: int | None = None) -> Outcome:
        got = f"{size} bytes" if size is not None else "larger than that"
        return self._error(
            ErrorCode.PAYLOAD_TOO_LARGE,
            f"request is {got}, the limit is {self.max_payload_bytes} bytes; send PNG/JPEG-encoded "
            "images or raise the server's --max-payload-mb",
            None,
            transport,
        )

    def refuse(self, error: ProtocolError, transport: str, robot_id: str | None = None) -> Outcome:
        """The structured error for a request a front-end could not translate, logged and counted."""
        return self._error(error.code, error.message, error.request_id, transport, robot_id)

    # ------------------------------------------------------------ infer
    def infer(self, payload: bytes, token: str | bytes | None, transport: str) -> Future:
        """Future[Outcome]; always completes, with a chunk or a structured error."""
        received, received_wall = time.monotonic(), time.time()
        done: Future = Future()
        if len(payload) > self.max_payload_bytes:
            done.set_result(self.too_large(transport, len(payload)))
            return done
        if not self.authorized(token):
            done.set_result(self._error(ErrorCode.UNAUTHORIZED, self.unauthorized_reason(token), None, transport))
            return done
        try:
            request = decode_request(payload)
            decode_ms = (time.monotonic() - received) * 1e3
            pending = self.engine.submit(request, received, decode_ms)
        except ProtocolError as err:
            done.set_result(self._error(err.code, err.message, err.request_id, transport))
            return done
        pending.add_done_callback(
            lambda f: done.set_result(
                self._finish(f, request.request_id, request.robot_id, received, received_wall, transport)
            )
        )
        return done

    def _finish(
        self, result: Future, request_id: str, robot_id: str, received: float, received_wall: float, transport: str
    ) -> Outcome:
        error = result.exception()
        if error is not None:
            if isinstance(error, ProtocolError):
                return self._error(error.code, error.message, request_id, transport, robot_id)
            log.error("request_id=%s robot=%s unexpected failure: %r", request_id, robot_id, error)
            return self._error(
                ErrorCode.INTERNAL, f"unexpected server error: {type(error).__name__}", request_id, transport, robot_id
            )
        outcome: EngineResult = result.result()
        encode_start = time.monotonic()
        chunk = ActionChunk(
            request_id=request_id,
            model_id=self.metadata.model_id,
            actions=outcome.chunk.actions,
            layout=ACTION_LAYOUT,
            frame="camera",
            num_tokens=outcome.chunk.num_tokens,
        )
        fields = chunk_fields(chunk)  # the reply's payload; packing the small envelope below is not timed
        timings = replace(outcome.timings, encode=(time.monotonic() - encode_start) * 1e3)
        body = encode_reply(
            InferReply(chunk=chunk, timings=timings, server_receive_time=received_wall, server_send_time=time.time()),
            fields,
        )
        total = time.monotonic() - received
        self._observe(timings, total)
        self.metrics.requests.labels(transport, "ok").inc()
        log.info(
            "request_id=%s robot=%s ok batch=%d tokens=%d queue=%.0fms compute=%.0fms total=%.0fms",
            request_id,
            robot_id,
            timings.batch_size,
            chunk.num_tokens,
            timings.queue_wait,
            timings.encoder + timings.transformer + timings.diffusion,
            total * 1e3,
        )
        return Outcome(body)

    def _observe(self, timings, total_s: float) -> None:
        for stage in STAGES:
            seconds = total_s if stage == "total" else getattr(timings, stage) / 1e3
            self.metrics.stage_seconds.labels(stage).observe(seconds)

    def _error(
        self, code: ErrorCode, message: str, request_id: str | None, transport: str, robot_id: str | None = None
    ) -> Outcome:
        self.metrics.requests.labels(transport, code.value).inc()
        level = logging.ERROR if code is ErrorCode.INTERNAL else logging.WARNING
        log.log(level, "request_id=%s robot=%s %s: %s", request_id, robot_id, code.value, message)
        return Outcome(encode_error(ErrorReply(code=code, message=message, request_id=request_id)), code)
