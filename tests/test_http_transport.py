"""HttpTransport against a real uvicorn server: the body goes out as one framed request, and the
transport keeps no reference to it once the call returns (httpx's response and its stream form a
cycle, so a body the response still held would live until the next garbage collection)."""

from __future__ import annotations

import gc
import hashlib
import socket
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import Response

from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.transport import HttpTransport, RequestHints, StreamingTransport
from rise_serve.protocol.wire import CONTENT_TYPE, InferRequest, encode_request_body

BODY_BYTES = 3_000_000  # a frame-sized body: several reads on the server's side


@pytest.fixture(scope="module")
def echo_url() -> Iterator[tuple[str, list[dict[str, object]]]]:
    """POST /v1/infer answers msgpack-typed bytes and records how each request was framed."""
    seen: list[dict[str, object]] = []
    app = FastAPI()

    @app.post("/v1/infer")
    async def infer(request: Request) -> Response:
        body = await request.body()
        seen.append(
            {
                "length": request.headers.get("content-length"),
                "chunked": "transfer-encoding" in request.headers,
                "size": len(body),
                "head": body[:16],
                "digest": hashlib.sha256(body).digest(),
            }
        )
        return Response(b"\x81\xa2ok\xc3", media_type=CONTENT_TYPE)

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}", seen
    server.should_exit = True
    thread.join(10)
    sock.close()


def test_the_body_goes_out_with_its_length_and_whole(echo_url):
    url, seen = echo_url
    transport = HttpTransport(url)
    payload = bytes(range(256)) * (BODY_BYTES // 256)
    try:
        assert transport.infer(payload, 10, RequestHints("r-1", "robot", None)) == b"\x81\xa2ok\xc3"
    finally:
        transport.close()
    digest = hashlib.sha256(payload).digest()
    assert seen[-1] == {
        "length": str(len(payload)),
        "chunked": False,
        "size": len(payload),
        "head": payload[:16],
        "digest": digest,
    }


def test_a_request_body_arrives_whole_under_its_declared_length(echo_url):
    """infer_body streams the parts (copied 256 KiB at a time) under the declared length: the
    server gets exactly the joined message, not a chunked one."""
    url, seen = echo_url
    rng = np.random.default_rng(3)
    frame = RGBD(
        color=rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8),
        depth=rng.integers(0, 4000, (720, 1280), dtype=np.uint16),
        intrinsics=Intrinsics(900.0, 900.0, 640.0, 360.0),
        depth_scale=0.001,
    )
    body = encode_request_body(InferRequest("r-2", "robot", frame, seed=2))
    joined = body.join()
    transport = HttpTransport(url)
    try:
        assert isinstance(transport, StreamingTransport)
        assert transport.infer_body(body, 10, RequestHints("r-2", "robot", None)) == b"\x81\xa2ok\xc3"
    finally:
        transport.close()
    assert seen[-1]["length"] == str(len(joined)) and seen[-1]["chunked"] is False
    assert seen[-1]["digest"] == hashlib.sha256(joined).digest()


def test_the_transport_lets_the_body_go_when_the_call_returns(echo_url):
    url, _ = echo_url
    transport = HttpTransport(url)
    payload = bytes(BODY_BYTES)
    alone = sys.getrefcount(payload)
    gc.disable()  # what a collection would free is what this test looks for
    try:
        transport.infer(payload, 10)
        transport.infer(payload, 10)  # a keep-alive connection that served a request before
        assert sys.getrefcount(payload) == alone
    finally:
        gc.enable()
        transport.close()


def test_a_sent_request_body_keeps_no_hold_on_the_frame(echo_url):
    """The pieces' generator ends with the body sent, so nothing but the caller holds the frame."""
    url, _ = echo_url
    transport = HttpTransport(url)
    color = np.zeros((720, 1280, 3), np.uint8)
    frame = RGBD(color, np.zeros((720, 1280), np.uint16), Intrinsics(900.0, 900.0, 640.0, 360.0), 0.001)
    alone = sys.getrefcount(color)
    gc.disable()
    try:
        body = encode_request_body(InferRequest("r-3", "robot", frame))
        assert sys.getrefcount(color) > alone  # the body's view holds the colour image
        transport.infer_body(body, 10)
        del body
        assert sys.getrefcount(color) == alone
    finally:
        gc.enable()
        transport.close()
