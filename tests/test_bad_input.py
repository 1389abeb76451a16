"""Bad input against a real server, over both transports: every case gets a structured 4xx
(never a 500, never silence), no internal text reaches the client, and the server keeps
serving. Also the transport-level cases: a body shorter than its Content-Length, a Zenoh query
on a wildcard, health checks while a large image decodes, and what a client sees while the
server starts.
"""

from __future__ import annotations

import socket
import threading
import time

import httpx
import numpy as np
import pytest
import zenoh
from helpers import GOLDEN_PREFIX, GOLDEN_TOKEN, ServerProcess, downscaled, metric
from malformed import cases, leaks_internals

from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import HttpTransport, ZenohTransport
from rise_serve.protocol.wire import (
    CONTENT_TYPE,
    ErrorCode,
    ErrorReply,
    InferReply,
    InferRequest,
    decode_reply,
    encode_request,
)
from rise_serve.protocol.zenoh_config import zenoh_config

TOKEN, PREFIX = GOLDEN_TOKEN, GOLDEN_PREFIX


@pytest.fixture(scope="module")
def small(frames_dir) -> RGBD:
    """A quarter-resolution real frame (320x180), so the valid requests here stay cheap."""
    return downscaled(RecordedFrames(frames_dir).frame(0), 4)


def http_call(server: ServerProcess, payload: bytes) -> tuple[int, str, bytes]:
    response = httpx.post(
        f"{server.url}/v1/infer",
        content=payload,
        headers={"authorization": f"Bearer {TOKEN}", "content-type": CONTENT_TYPE},
        timeout=120,
    )
    return response.status_code, response.headers.get("content-type", ""), response.content


def zenoh_call(session: zenoh.Session, payload: bytes, key: str = f"{PREFIX}/infer") -> list[zenoh.Reply]:
    return list(session.get(key, payload=payload, attachment=TOKEN.encode(), timeout=120))


@pytest.fixture(scope="module")
def session(golden_server):
    opened = zenoh.open(zenoh_config("client", connect=[golden_server.zenoh_endpoint]))
    yield opened
    opened.close()


def answer_of(transport: str, golden_server, session, payload: bytes) -> ErrorReply | InferReply:
    """The reply, after checking the transport-level promise: msgpack with a 4xx/200 status over
    HTTP, exactly one reply over Zenoh."""
    if transport == "http":
        status, content_type, body = http_call(golden_server, payload)
        assert content_type == CONTENT_TYPE, (status, body[:200])
        assert status < 500 or status == 503, f"HTTP {status}: {body[:200]!r}"
        return decode_reply(body)
    replies = zenoh_call(session, payload)
    assert len(replies) == 1, f"{len(replies)} replies"
    sample = replies[0].ok if replies[0].ok is not None else replies[0].err
    return decode_reply(sample.payload.to_bytes())


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_every_malformed_request_gets_a_structured_client_error(golden_server, session, small, transport):
    for name, (payload, expected) in cases(small).items():
        reply = answer_of(transport, golden_server, session, payload)
        assert isinstance(reply, ErrorReply), f"{name}: {reply}"
        assert reply.code in expected, f"{name}: {reply.code.value}: {reply.message}"
        assert leaks_internals(reply.message) == [], f"{name}: {reply.message!r}"
    # and the server still serves
    good = answer_of(transport, golden_server, session, encode_request(InferRequest("ok", "robot-ok", small, seed=0)))
    assert isinstance(good, InferReply), good


def test_a_huge_png_is_refused_from_its_header_not_decoded(golden_server, session, small):
    """The 69-byte PNG that claims 30000x30000: the reply names the header, so nothing was decoded."""
    name = "png header claims 30000x30000 colour"
    payload, _ = cases(small)[name]
    for transport in ("http", "zenoh"):
        reply = answer_of(transport, golden_server, session, payload)
        assert reply.code is ErrorCode.BAD_REQUEST and "png header says 30000x30000" in reply.message


def test_a_body_shorter_than_its_content_length_does_not_hold_the_connection(golden_server):
    """The server waits --body-timeout-s (1 s here) for the rest, then answers 408 and closes."""
    with socket.create_connection(("127.0.0.1", golden_server.http_port), timeout=30) as sock:
        head = (
            f"POST /v1/infer HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: {CONTENT_TYPE}\r\nContent-Length: 100000\r\n\r\n"
        )
        sock.sendall(head.encode() + b"\x8f" + b"\0" * 999)
        started = time.monotonic()
        received = b""
        while chunk := sock.recv(65536):  # until the server closes the connection
            received += chunk
        held = time.monotonic() - started
    head_text, _, body = received.partition(b"\r\n\r\n")
    assert head_text.startswith(b"HTTP/1.1 408"), received[:200]
    assert decode_reply(body).code is ErrorCode.BAD_REQUEST
    assert held < 10, f"the connection was held {held:.1f} s (12 s and more before the body timeout)"


def test_a_wildcard_zenoh_query_never_runs_inference(golden_server, session, small):
    """<prefix>/** reaches the shared and the replica queryables: nothing is computed, one refusal."""
    batches = metric(golden_server, "rise_batch_size_count")
    payload = encode_request(InferRequest("w-1", "robot-w", small, seed=0))
    replies = zenoh_call(session, payload, key=f"{PREFIX}/**")
    errors = [decode_reply(r.err.payload.to_bytes()) for r in replies if r.err is not None]
    infer_oks = [r for r in replies if r.ok is not None and str(r.ok.key_expr).endswith("/infer")]
    assert infer_oks == [] and len(errors) == 1, replies
    assert errors[0].code is ErrorCode.BAD_REQUEST and "exact key" in errors[0].message
    assert metric(golden_server, "rise_batch_size_count") == batches, "no batch ran"
    # the exact key still works
    (exact,) = zenoh_call(session, payload)
    assert isinstance(decode_reply(exact.ok.payload.to_bytes()), InferReply)


def _smooth_png_frame(side: int) -> bytes:
    """A side x side request whose PNGs are small on the wire but slow to decode."""
    ramp = np.linspace(0, 255, side, dtype=np.float32)
    colour = np.broadcast_to(ramp.astype(np.uint8)[None, :, None], (side, side, 3)).copy()
    depth = np.zeros((side, side), np.uint16)  # no points: cheap once decoded
    frame = RGBD(color=colour, depth=depth, intrinsics=Intrinsics(side, side, side / 2, side / 2))
    return encode_request(InferRequest("big-1", "robot-big", frame, seed=0), "png", "png")


def test_health_answers_while_a_large_image_decodes(golden_server):
    """Decoding runs off the event loop: /healthz answers before a 4096x4096 PNG frame is done."""
    payload = _smooth_png_frame(4096)
    done: dict[str, float] = {}

    def infer() -> None:
        http_call(golden_server, payload)
        done["infer"] = time.monotonic()

    worker = threading.Thread(target=infer)
    worker.start()
    time.sleep(0.05)  # the body is on its way
    health = httpx.get(f"{golden_server.url}/healthz", timeout=30)
    done["health"] = time.monotonic()
    worker.join(120)
    assert health.json() == {"status": "alive"}
    assert done["health"] < done["infer"], "the health check waited for the frame"


def test_while_starting_every_request_gets_a_structured_starting_refusal(golden_ckpt, golden_bundle, tmp_path):
    """Transports come up before the model loads: 'overloaded' (starting) with a retry hint,
    over HTTP and Zenoh, never a refused connection once listening or an empty Zenoh reply."""
    process = ServerProcess(golden_ckpt, tmp_path, "--max-wait-ms", "600000").start(wait_ready=False)
    frame = RGBD(color=np.zeros((8, 8, 3), np.uint8), depth=np.zeros((8, 8), np.uint16),
                 intrinsics=Intrinsics(8, 8, 4, 4))  # fmt: skip
    payload = encode_request(InferRequest("s-1", "robot-s", frame, seed=0))
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            try:
                ready = httpx.get(f"{process.url}/readyz", timeout=5)
            except httpx.TransportError:
                time.sleep(0.1)  # not listening yet (importing)
                continue
            if ready.status_code == 200:
                break
            assert ready.json()["state"] == "starting"
            for transport in (HttpTransport(process.url), ZenohTransport(PREFIX, (process.zenoh_endpoint,))):
                try:
                    reply = decode_reply(transport.infer(payload, 30))
                finally:
                    transport.close()
                if httpx.get(f"{process.url}/readyz", timeout=5).status_code == 200:
                    continue  # became ready meanwhile: any answer is fine
                assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.OVERLOADED, reply
                assert "starting" in reply.message and reply.retry_after_ms
                seen.append(type(transport).__name__)
            time.sleep(0.2)
    finally:
        process.stop()
    assert {"HttpTransport", "ZenohTransport"} <= set(seen), f"starting replies seen: {seen}"
