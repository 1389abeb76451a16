"""Transport-independent request handling: size cap, auth, envelope, admission, encode, metrics, logs.

Both transports hand raw bytes and the caller's token to `InferenceService.infer` and get back
a future of `Outcome`: the encoded reply (a chunk or a structured error), its error code and
retry hint. `infer` itself only parses the message envelope and asks the engine to admit it
(no image is decoded on the caller's thread), so a refusal costs a millisecond or two.

Until the model is loaded (`attach`), every request is answered `overloaded` ("starting").
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import time
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from ..protocol.diagnostics import Diagnostics
from ..protocol.errors import internal_message
from ..protocol.messages import ACTION_LAYOUT
from ..protocol.wire import (
    ActionChunk,
    ErrorCode,
    ErrorReply,
    InferReply,
    ModelMetadata,
    ProtocolError,
    RequestEnvelope,
    chunk_fields,
    encode_error,
    encode_metadata,
    encode_reply,
    parse_request,
)
from .metrics import STAGES, ServerMetrics
from .planner import STARTING_RETRY_MS
from .robot_log import RobotLog

if TYPE_CHECKING:  # the engine (and torch) load with the model, after the transports are up
    from .engine import Engine
    from .jobs import EngineResult

log = logging.getLogger("rise_serve.server")


@dataclass(frozen=True)
class Outcome:
    body: bytes
    error: ErrorCode | None = None  # None: a chunk
    retry_after_ms: int | None = None


_DEBUG_LABEL = b"rise-serve /debug cookie"


class InferenceService:
    def __init__(
        self,
        metrics: ServerMetrics,
        token: str | None = None,
        max_payload_bytes: int = 16 << 20,
        max_frame_pixels: int = 4096 * 4096,
        robots: RobotLog | None = None,
    ):
        self.metrics = metrics
        self.engine: Engine | None = None
        self.metadata: ModelMetadata | None = None
        self.robots = robots  # what /debug shows
        self._token = token.encode() if token else None
        self._debug_pass = (
            None
            if self._token is None
            else hmac.new(self._token, b"rise-serve /debug cookie", hashlib.sha256).hexdigest()
        )
        self.max_payload_bytes = max_payload_bytes
        self.max_frame_pixels = max_frame_pixels
        self._metadata_body = b""

    def attach(self, engine: Engine, metadata: ModelMetadata) -> None:
        """Serve this engine's model from now on (called once it is loaded)."""
        self._metadata_body = encode_metadata(metadata)
        if not self.protected:  # under a token the model's identity is for token holders only
            labels = (metadata.model_id, metadata.model_name, str(metadata.untrained).lower())
            self.metrics.model_info.labels(*labels).set(1)
        self.metadata, self.engine = metadata, engine

    @property
    def protected(self) -> bool:
        return self._token is not None

    # ------------------------------------------------------------ checks
    def authorized(self, token: str | bytes | None) -> bool:
        if self._token is None:
            return True
        if token is None:
            return False
        given = token.encode() if isinstance(token, str) else token
        return hmac.compare_digest(given, self._token)  # constant time

    def debug_pass(self) -> str | None:
        """What the /debug cookie holds instead of the token: an HMAC of it, so a cookie that leaks
        (a browser profile, a proxy's log) opens the debug page but not the API; None without a token."""
        return self._debug_pass

    def debug_pass_matches(self, value: str) -> bool:
        return self._debug_pass is None or hmac.compare_digest(value.encode(), self._debug_pass.encode())

    @staticmethod
    def unauthorized_reason(token: str | bytes | None) -> str:
        # the Python fix first: most callers are RiseClient or rise-load, not hand-written requests
        fix = (
            "pass the server's token: ClientConfig(token=...) in Python, --token (or $RISE_SERVE_TOKEN) for "
            "rise-load and rise-view; on the wire, 'Authorization: Bearer <token>' (HTTP) or the query "
            "attachment (Zenoh)"
        )
        return f"missing access token: {fix}" if token is None else f"wrong access token: {fix}"

    def metadata_body(self, token: str | bytes | None) -> Outcome:
        if not self.authorized(token):
            return self.error(ErrorCode.UNAUTHORIZED, self.unauthorized_reason(token), None, "metadata")
        if self.metadata is None:
            return self._starting(None, "metadata")
        return Outcome(self._metadata_body)

    def too_large(self, transport: str, size: int | None = None) -> Outcome:
        got = f"request is {size} bytes" if size is not None else "request is over the limit"
        return self.error(
            ErrorCode.PAYLOAD_TOO_LARGE,
            f"{got}, the limit is {self.max_payload_bytes} bytes; send PNG/JPEG-encoded "
            "images or raise the server's --max-payload-mb",
            None,
            transport,
        )

    def refuse(self, error: ProtocolError, transport: str, robot_id: str | None = None) -> Outcome:
        """The structured error for a request a front-end could not translate, logged and counted."""
        retry = 1000 if error.code is ErrorCode.OVERLOADED else None  # every 'overloaded' says when to retry
        return self.error(error.code, error.message, error.request_id, transport, robot_id, retry)

    # ------------------------------------------------------------ infer
    def infer(
        self,
        payload: bytes | memoryview,
        token: str | bytes | None,
        transport: str,
        claimed: tuple[str | None, str | None] = (None, None),
    ) -> Future:
        """Future[Outcome]; always completes, with a chunk or a structured error.

        claimed: the (request_id, robot_id) the transport was told before the body (HTTP's hint
        headers), for the log and the reply of a request refused before its body is parsed."""
        received, received_wall = time.monotonic(), time.time()
        done: Future = Future()
        request_id, robot_id = claimed
        if len(payload) > self.max_payload_bytes:
            done.set_result(self.too_large(transport, len(payload)))
            return done
        if not self.authorized(token):
            unauthorized = self.unauthorized_reason(token)
            done.set_result(self.error(ErrorCode.UNAUTHORIZED, unauthorized, request_id, transport, robot_id))
            return done
        try:
            envelope = parse_request(payload)
            request_id, robot_id = envelope.request_id, envelope.robot_id
            self._check_size(envelope)
            if self.engine is None:
                done.set_result(self._starting(request_id, transport, robot_id))
                return done
            pending = self.engine.submit(envelope, received)
        except ProtocolError as err:
            request_id = err.request_id or request_id
            reply = self.error(err.code, err.message, request_id, transport, robot_id, err.retry_after_ms)
            done.set_result(reply)
            return done
        pending.add_done_callback(
            lambda f: done.set_result(self._reply(f, envelope, received, received_wall, transport))
        )
        return done

    def _reply(
        self, result: Future, envelope: RequestEnvelope, received: float, received_wall: float, transport: str
    ) -> Outcome:
        """`_finish`, or `internal` if it fails: the future must complete, else the front-end waits forever."""
        try:
            return self._finish(result, envelope, received, received_wall, transport)
        except Exception:  # a server bug while replying: logged with its traceback, answered, never lost
            log.exception("request_id=%s robot=%s replying failed", envelope.request_id, envelope.robot_id)
            return self._internal(envelope, transport)

    def _internal(self, envelope: RequestEnvelope, transport: str) -> Outcome:
        """`internal` for a failure the server's log explains (its details are not for clients)."""
        message = internal_message("the server failed", envelope.request_id)
        return self.error(ErrorCode.INTERNAL, message, envelope.request_id, transport, envelope.robot_id)

    def refuse_early(
        self, deadline_ms: float | None, request_id: str | None, robot_id: str | None, transport: str
    ) -> Outcome | None:
        """The `overloaded` reply for a request known only by its hints (HTTP headers, before the
        body), when admission would refuse it now; None: read the body and admit it as usual."""
        if self.engine is None:
            return self._starting(request_id, transport, robot_id)
        refused = self.engine.refusal(deadline_ms, time.monotonic(), request_id)
        if refused is None:
            return None
        return self.error(refused.code, refused.message, request_id, transport, robot_id, refused.retry_after_ms)

    def _check_size(self, envelope: RequestEnvelope) -> None:
        pixels = envelope.color.pixels
        if pixels > self.max_frame_pixels:
            raise ProtocolError(
                ErrorCode.PAYLOAD_TOO_LARGE,
                f"a {envelope.width}x{envelope.height} frame has {pixels} pixels, this server takes at most "
                f"{self.max_frame_pixels} (--max-megapixels); send a smaller frame",
                envelope.request_id,
            )

    def _starting(self, request_id: str | None, transport: str, robot_id: str | None = None) -> Outcome:
        self.metrics.refusals.labels("starting").inc()
        return self.error(
            ErrorCode.OVERLOADED,
            "the server is starting: the model is loading; retry shortly",
            request_id,
            transport,
            robot_id,
            retry_after_ms=STARTING_RETRY_MS,
        )

    def _finish(
        self, result: Future, envelope: RequestEnvelope, received: float, received_wall: float, transport: str
    ) -> Outcome:
        request_id, robot_id = envelope.request_id, envelope.robot_id
        error = result.exception()
        if error is not None:
            if isinstance(error, ProtocolError):
                return self.error(
                    error.code,
                    error.message,
                    request_id,
                    transport,
                    robot_id,
                    error.retry_after_ms,
                    error.diagnostics,
                )
            log.error("request_id=%s robot=%s unexpected failure: %r", request_id, robot_id, error)
            return self._internal(envelope, transport)
        outcome: EngineResult = result.result()
        assert self.metadata is not None  # an engine result implies an attached model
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
        encoded_ms = (time.monotonic() - encode_start) * 1e3
        timings = replace(outcome.timings, encode=outcome.timings.encode + encoded_ms)
        body = encode_reply(
            InferReply(
                chunk=chunk,
                timings=timings,
                server_receive_time=received_wall,
                server_send_time=time.time(),
                diagnostics=outcome.diagnostics,
                scene=outcome.scene,
            ),
            fields,
        )
        total = time.monotonic() - received
        self._observe(timings, total)
        self.metrics.requests.labels(transport, "ok").inc()
        warnings = self.metrics.count_warnings(robot_id, outcome.diagnostics)
        if self.robots is not None:
            self.robots.record(
                robot_id, request_id, transport, total * 1e3, timings, outcome.diagnostics, outcome.frame, chunk.actions
            )
        log.info(
            "request_id=%s robot=%s ok batch=%d tokens=%d queue=%.0fms compute=%.0fms total=%.0fms%s",
            request_id,
            robot_id,
            timings.batch_size,
            chunk.num_tokens,
            timings.queue_wait,
            timings.encoder + timings.transformer + timings.diffusion,
            total * 1e3,
            f" warnings={','.join(warnings)}" if warnings else "",
        )
        return Outcome(body)

    def _observe(self, timings, total_s: float) -> None:
        for stage in STAGES:
            seconds = total_s if stage == "total" else getattr(timings, stage) / 1e3
            self.metrics.stage_seconds.labels(stage).observe(seconds)

    def error(
        self,
        code: ErrorCode,
        message: str,
        request_id: str | None,
        transport: str,
        robot_id: str | None = None,
        retry_after_ms: int | None = None,
        diagnostics: Diagnostics | None = None,
    ) -> Outcome:
        self.metrics.requests.labels(transport, code.value).inc()
        warnings = self.metrics.count_warnings(robot_id, diagnostics) if robot_id is not None else ()
        # refusals under load are expected and counted; client mistakes and failures stand out
        level = {ErrorCode.INTERNAL: logging.ERROR, ErrorCode.OVERLOADED: logging.INFO}.get(code, logging.WARNING)
        log.log(
            level,
            "request_id=%s robot=%s %s: %s%s",
            request_id,
            robot_id,
            code.value,
            message,
            f" warnings={','.join(warnings)}" if warnings else "",
        )
        reply = ErrorReply(
            code=code, message=message, request_id=request_id, retry_after_ms=retry_after_ms, diagnostics=diagnostics
        )
        return Outcome(encode_error(reply), code, retry_after_ms)
