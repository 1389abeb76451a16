"""HTTP transport: FastAPI routes over the transport-independent service."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response

from ..protocol.wire import CONTENT_TYPE
from .service import InferenceService, Outcome

_MSGPACK_BODY = {"content": {CONTENT_TYPE: {"schema": {"type": "string", "format": "binary"}}}}

DESCRIPTION = """\
RISE policy server. `POST /v1/infer` takes one RGB-D frame as a msgpack message and answers
with a 20-step action chunk in the camera frame, or a structured error
(`{"type": "error", "code": ..., "message": ...}`, code one of bad_request, unauthorized,
payload_too_large, empty_workspace, overloaded, deadline_exceeded, unsupported_version,
internal). Message layouts are in docs/protocol.md. When the server has a token, send
`Authorization: Bearer <token>`.
"""


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if header is None:
        return None
    scheme, _, value = header.partition(" ")
    return value.strip() if scheme.lower() == "bearer" else ""


def _response(outcome: Outcome) -> Response:
    status = 200 if outcome.error is None else outcome.error.http_status
    return Response(content=outcome.body, media_type=CONTENT_TYPE, status_code=status)


async def _read_capped(request: Request, limit: int) -> bytes | None:
    """The body, or None when it exceeds `limit` (checked before and while reading)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        return None
    chunks, size = [], 0
    async for part in request.stream():
        size += len(part)
        if size > limit:
            return None
        chunks.append(part)
    return b"".join(chunks)


def create_app(service: InferenceService, is_ready: Callable[[], bool], title: str = "rise-serve") -> FastAPI:
    app = FastAPI(title=title, description=DESCRIPTION, version="1")

    @app.post(
        "/v1/infer",
        summary="Action chunk for one RGB-D frame",
        response_class=Response,
        openapi_extra={"requestBody": {"required": True, **_MSGPACK_BODY}},
        responses={
            200: {"description": "msgpack `chunk` message", **_MSGPACK_BODY},
            400: {"description": "bad_request / unsupported_version (msgpack `error`)"},
            401: {"description": "unauthorized"},
            413: {"description": "payload_too_large"},
            422: {"description": "empty_workspace"},
            500: {"description": "internal"},
            503: {"description": "overloaded"},
            504: {"description": "deadline_exceeded"},
        },
    )
    async def infer(request: Request) -> Response:
        token = _bearer(request)
        body = await _read_capped(request, service.max_payload_bytes)
        if body is None:  # refused without buffering the rest
            return _response(service.too_large("http"))
        outcome = await asyncio.wrap_future(service.infer(body, token, "http"))
        return _response(outcome)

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
    async def readyz() -> JSONResponse:
        ready = is_ready()
        return JSONResponse({"ready": ready, "model_id": service.metadata.model_id}, status_code=200 if ready else 503)

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type="text/plain; version=0.0.4")

    return app
