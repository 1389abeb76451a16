"""HTTP transport: FastAPI routes over the transport-independent service.

The event loop only moves bytes: a request body is received there (with a pause limit, so a
body shorter than its Content-Length cannot hold a connection), then parsed, admitted and
decoded on threads, so /healthz, /readyz and /metrics answer at once however busy the
server is. A request whose headers declare its deadline (rise-deadline-ms) is judged from its
headers first: when it would be refused, its body is never buffered or parsed. Under --token,
/docs and /openapi.json are not served and /readyz names the model only to a caller with the
token (docs/protocol.md, "What is public").
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse, Response
from starlette.requests import ClientDisconnect

from ..protocol.fields import short_str
from ..protocol.wire import (
    CONTENT_TYPE,
    DEADLINE_HEADER,
    NO_DEADLINE,
    REQUEST_ID_HEADER,
    ROBOT_ID_HEADER,
    ErrorCode,
)
from .authorization import header_token
from .service import InferenceService, Outcome

_MSGPACK_BODY = {"content": {CONTENT_TYPE: {"schema": {"type": "string", "format": "binary"}}}}
INTAKE_THREADS = 2  # parsing and admission only: cheap, never behind decoding

DESCRIPTION = """\
RISE policy server. `POST /v1/infer` takes one RGB-D frame as a msgpack message and answers
with a 20-step action chunk in the camera frame, or a structured error
(`{"type": "error", "code": ..., "message": ...}`, code one of bad_request, unauthorized,
payload_too_large, empty_workspace, overloaded, deadline_exceeded, unsupported_version,
internal; `overloaded` carries `retry_after_ms` and a Retry-After header). Message layouts
are in docs/protocol.md. When the server has a token, send `Authorization: Bearer <token>`.
"""


def _bearer(request: Request) -> str | None:
    return header_token(request.headers.get("authorization"))


def _response(outcome: Outcome, status: int | None = None, close: bool = False) -> Response:
    headers = {}
    if outcome.retry_after_ms is not None:
        headers["retry-after"] = str(max(1, math.ceil(outcome.retry_after_ms / 1e3)))  # whole seconds
    if close:  # the rest of an unread body must not be taken for the next request
        headers["connection"] = "close"
    if status is None:
        status = 200 if outcome.error is None else outcome.error.http_status
    return Response(content=outcome.body, media_type=CONTENT_TYPE, status_code=status, headers=headers)


def refused_from_headers(request: Request, service: InferenceService) -> Response | None:
    """`overloaded` from the hint headers alone, before any of the body is read; None: read it.

    Only a request that declares its budget (rise-deadline-ms: the body's deadline_ms, or "none"
    for --max-wait-ms) is judged here. The reply keeps the connection: uvicorn's parser skips the
    unread rest of the body.
    """
    declared = request.headers.get(DEADLINE_HEADER)
    if declared is None:
        return None
    request_id = short_str(request.headers.get(REQUEST_ID_HEADER))
    deadline_ms = None if declared == NO_DEADLINE else _milliseconds(declared)
    if deadline_ms is not None and not (math.isfinite(deadline_ms) and deadline_ms > 0):
        message = (
            f"the {DEADLINE_HEADER} header must be the body's deadline_ms, a positive number of milliseconds, "
            f'or "{NO_DEADLINE}" when the body has none; got "{declared[:40]}"'
        )
        return _response(service.error(ErrorCode.BAD_REQUEST, message, request_id, "http"), close=True)
    outcome = service.refuse_early(deadline_ms, request_id, short_str(request.headers.get(ROBOT_ID_HEADER)), "http")
    return None if outcome is None else _response(outcome)


def _milliseconds(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


class BodyTooLarge(Exception):
    pass


class BodyStalled(Exception):
    def __init__(self, received: int):
        self.received = received


def declared_length(request: Request) -> int | None:
    declared = request.headers.get("content-length")
    return int(declared) if declared is not None and declared.isdigit() else None


async def read_body(request: Request, limit: int, pause_s: float) -> bytes:
    """The body; BodyTooLarge once more than `limit` arrived (the route refuses a declared length
    over it first), BodyStalled when no part of it arrives for `pause_s` (a client that declared
    more than it sends).

    One watchdog timer per request, not a timeout per part: a 4.4 MB body arrives in dozens.
    """
    loop = asyncio.get_running_loop()
    reader = asyncio.current_task()
    assert reader is not None
    progress, stalled = loop.time(), False
    timer: asyncio.TimerHandle

    def watch() -> None:
        nonlocal timer, stalled
        idle = loop.time() - progress
        if idle >= pause_s:
            stalled = True
            reader.cancel()
        else:
            timer = loop.call_later(pause_s - idle, watch)

    timer = loop.call_later(pause_s, watch)
    parts: list[bytes] = []
    size = 0
    try:
        async for part in request.stream():
            progress = loop.time()
            size += len(part)
            if size > limit:
                raise BodyTooLarge
            parts.append(part)
    except asyncio.CancelledError:
        if not stalled:
            raise
        if hasattr(reader, "uncancel"):  # Python 3.11+: this cancellation is handled here
            reader.uncancel()
        raise BodyStalled(size) from None
    finally:
        timer.cancel()
    return b"".join(parts)


def create_app(
    service: InferenceService,
    state: Callable[[], str],
    title: str = "rise-serve",
    body_pause_s: float = 5.0,
    routers: Sequence[APIRouter] = (),
    unreachable: Callable[[], str | None] = lambda: None,
) -> FastAPI:
    """`state()` is the server's lifecycle state: starting, ready or draining; `unreachable()` why
    robots cannot reach a ready server now (another front-end's link), or None."""
    protected = service.protected
    app = FastAPI(
        title=title,
        description=DESCRIPTION,
        version="1",
        docs_url=None if protected else "/docs",
        redoc_url=None if protected else "/redoc",
        openapi_url=None if protected else "/openapi.json",
    )
    intake = ThreadPoolExecutor(INTAKE_THREADS, thread_name_prefix="rise-http-intake")
    app.router.add_event_handler("shutdown", lambda: intake.shutdown(wait=False, cancel_futures=True))
    for router in routers:  # e.g. /debug (server/debug.py)
        app.include_router(router)

    @app.post(
        "/v1/infer",
        summary="Action chunk for one RGB-D frame",
        response_class=Response,
        openapi_extra={"requestBody": {"required": True, **_MSGPACK_BODY}},
        responses={
            200: {"description": "msgpack `chunk` message", **_MSGPACK_BODY},
            400: {"description": "bad_request / unsupported_version (msgpack `error`)"},
            401: {"description": "unauthorized"},
            408: {"description": "bad_request: the body stopped arriving before its Content-Length"},
            413: {"description": "payload_too_large"},
            422: {"description": "empty_workspace"},
            500: {"description": "internal"},
            503: {"description": "overloaded (with Retry-After)"},
            504: {"description": "deadline_exceeded"},
        },
    )
    async def infer(request: Request) -> Response:
        token = _bearer(request)
        # the ids the hint headers claim: what the log and a refusal before the body can name
        claimed = (short_str(request.headers.get(REQUEST_ID_HEADER)), short_str(request.headers.get(ROBOT_ID_HEADER)))
        if not service.authorized(token):  # before reading a body nobody may send
            reason = service.unauthorized_reason(token)
            unauthorized = service.error(ErrorCode.UNAUTHORIZED, reason, claimed[0], "http", claimed[1])
            return _response(unauthorized, close=True)
        declared = declared_length(request)
        if declared is not None and declared > service.max_payload_bytes:  # a retry would not help it
            return _response(service.too_large("http", declared), close=True)
        refused = refused_from_headers(request, service)
        if refused is not None:
            return refused
        try:
            body = await read_body(request, service.max_payload_bytes, body_pause_s)
        except BodyTooLarge:  # a body longer than declared (or without a length): refused without buffering the rest
            return _response(service.too_large("http"), close=True)
        except BodyStalled as stalled:
            message = (
                f"the request body stopped arriving: {stalled.received} of {request.headers.get('content-length')} "
                f"declared bytes, then nothing for {body_pause_s:g} s; send the whole body"
            )
            stalled_reply = service.error(ErrorCode.BAD_REQUEST, message, claimed[0], "http", claimed[1])
            return _response(stalled_reply, status=408, close=True)
        except ClientDisconnect:
            return Response(status_code=400)  # nobody is listening any more
        loop = asyncio.get_running_loop()
        pending = await loop.run_in_executor(intake, service.infer, body, token, "http", claimed)
        return _response(await asyncio.wrap_future(pending))

    @app.get(
        "/v1/metadata",
        summary="The served model: configuration, horizon, action layout, inputs",
        response_class=Response,
        responses={200: {"description": "msgpack `metadata` message", **_MSGPACK_BODY}},
    )
    async def metadata(request: Request) -> Response:
        return _response(service.metadata_body(_bearer(request)))

    @app.get("/healthz", summary="Liveness: the process is up")
    async def healthz() -> dict[str, str]:
        return {"status": "alive"}

    @app.get("/readyz", summary="Readiness: the model is loaded, warmed up and accepting requests")
    async def readyz(request: Request) -> JSONResponse:
        now = state()
        reason = unreachable() if now == "ready" else None
        if reason is not None:
            now = "unreachable"
        body: dict[str, object] = {"ready": now == "ready", "state": now, **({"reason": reason} if reason else {})}
        if service.metadata is not None and service.authorized(_bearer(request)):
            body["model_id"] = service.metadata.model_id
        return JSONResponse(body, status_code=200 if now == "ready" else 503)

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type="text/plain; version=0.0.4")

    return app
