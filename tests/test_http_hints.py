"""HTTP hint headers: a request that declares its deadline in the headers is refused before its
body is read, on a connection that stays usable; one that would be admitted is read and served."""

from __future__ import annotations

import socket
from urllib.parse import urlsplit

import msgpack
import pytest
from helpers import GOLDEN_TOKEN

from rise_serve.client.policy_client import PolicyClient
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import HttpTransport, RequestHints
from rise_serve.protocol.wire import (
    CONTENT_TYPE,
    DEADLINE_HEADER,
    REQUEST_ID_HEADER,
    ROBOT_ID_HEADER,
    ErrorCode,
    ErrorReply,
    InferReply,
    decode_reply,
    decode_request,
    encode_error,
)

BODY_BYTES = 1_000_000
IMPOSSIBLE_MS = 0.001  # no server answers within a microsecond, idle or not: always refused


class RawHttp:
    """One keep-alive HTTP/1.1 connection driven byte by byte, so that a body can be held back."""

    def __init__(self, url: str):
        parts = urlsplit(url)
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=60)
        self.buffer = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def response(self) -> tuple[int, dict[str, str], bytes]:
        while b"\r\n\r\n" not in self.buffer:
            self._fill()
        head, self.buffer = self.buffer.split(b"\r\n\r\n", 1)
        status_line, *lines = head.decode("latin-1").split("\r\n")
        headers = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines)}
        length = int(headers.get("content-length", "0"))
        while len(self.buffer) < length:
            self._fill()
        body, self.buffer = self.buffer[:length], self.buffer[length:]
        return int(status_line.split()[1]), headers, body

    def _fill(self) -> None:
        data = self.sock.recv(1 << 16)
        if not data:
            raise ConnectionError("the server closed the connection")
        self.buffer += data

    def close(self) -> None:
        self.sock.close()


def infer_head(extra: dict[str, str], length: int = BODY_BYTES) -> bytes:
    headers = {
        "host": "test",
        "authorization": f"Bearer {GOLDEN_TOKEN}",
        "content-type": CONTENT_TYPE,
        "content-length": str(length),
        **extra,
    }
    return ("POST /v1/infer HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n").encode()


def test_a_hinted_refusal_comes_before_the_body_and_keeps_the_connection(golden_server):
    """Headers only, no body byte sent: reading the body would end in 408 after the server's body
    timeout (--body-timeout-s), so an `overloaded` reply here was made from the headers. The rest
    of the body is then skipped and the same connection serves the next request."""
    raw = RawHttp(golden_server.url)
    try:
        hints = {REQUEST_ID_HEADER: "early-1", ROBOT_ID_HEADER: "robot-early", DEADLINE_HEADER: str(IMPOSSIBLE_MS)}
        raw.send(infer_head(hints))
        status, headers, body = raw.response()
        assert status == 503 and headers["content-type"] == CONTENT_TYPE
        assert int(headers["retry-after"]) >= 1 and headers.get("connection") != "close"
        reply = decode_reply(body)
        assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.OVERLOADED, reply
        assert reply.request_id == "early-1" and reply.retry_after_ms
        assert "deadline_ms" in reply.message

        raw.send(b"\x00" * BODY_BYTES)  # the body the client was sending meanwhile: skipped, not parsed
        raw.send(f"GET /healthz HTTP/1.1\r\nhost: test\r\nauthorization: Bearer {GOLDEN_TOKEN}\r\n\r\n".encode())
        status, _, body = raw.response()
        assert status == 200 and b"alive" in body
    finally:
        raw.close()


def test_a_client_that_expects_100_continue_gets_the_refusal_instead(golden_server):
    """`Expect: 100-continue` (curl's way with large bodies): the refusal is the first answer, so
    such a client never sends the body of a refused request."""
    raw = RawHttp(golden_server.url)
    try:
        hints = {REQUEST_ID_HEADER: "early-2", DEADLINE_HEADER: str(IMPOSSIBLE_MS)}
        raw.send(infer_head({"expect": "100-continue", **hints}))
        status, _, body = raw.response()
    finally:
        raw.close()
    reply = decode_reply(body)
    assert status == 503 and isinstance(reply, ErrorReply) and reply.code is ErrorCode.OVERLOADED, (status, reply)
    assert reply.request_id == "early-2"


@pytest.mark.parametrize("declared", ["soon", "-5", "0", "nan", "inf", "None", ""])
def test_a_malformed_deadline_header_is_a_bad_request(golden_server, declared):
    raw = RawHttp(golden_server.url)
    try:
        raw.send(infer_head({REQUEST_ID_HEADER: "bad-hint", DEADLINE_HEADER: declared}))
        status, headers, body = raw.response()
    finally:
        raw.close()
    assert status == 400 and headers.get("connection") == "close"  # its body is never read
    reply = decode_reply(body)
    assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.BAD_REQUEST
    assert DEADLINE_HEADER in reply.message and reply.request_id == "bad-hint"


def test_a_body_declared_too_large_is_refused_as_such_before_any_overload(golden_server):
    """A retry would never help a body over --max-payload-mb (6 MB here): payload_too_large, even
    with a deadline no server meets."""
    raw = RawHttp(golden_server.url)
    try:
        raw.send(infer_head({REQUEST_ID_HEADER: "big", DEADLINE_HEADER: str(IMPOSSIBLE_MS)}, length=7 << 20))
        status, headers, body = raw.response()
    finally:
        raw.close()
    reply = decode_reply(body)
    assert status == 413 and isinstance(reply, ErrorReply) and reply.code is ErrorCode.PAYLOAD_TOO_LARGE, reply
    assert f"request is {7 << 20} bytes" in reply.message, "the declared size is named"
    assert headers.get("connection") == "close"


def test_the_http_transport_sends_its_hints(golden_server):
    """A body the server cannot parse: with hints that declare an impossible deadline the server
    refuses from the headers and never parses it (overloaded); without hints it is a bad request."""
    transport = HttpTransport(golden_server.url, GOLDEN_TOKEN)
    garbage = msgpack.packb({"v": 1, "not": "a request"})
    try:
        hinted = decode_reply(transport.infer(garbage, 60, RequestHints("hinted-1", "robot-h", IMPOSSIBLE_MS)))
        plain = decode_reply(transport.infer(garbage, 60))
        no_deadline = decode_reply(transport.infer(garbage, 60, RequestHints("hinted-2", "robot-h")))
    finally:
        transport.close()
    assert isinstance(hinted, ErrorReply) and hinted.code is ErrorCode.OVERLOADED, hinted
    assert hinted.request_id == "hinted-1"
    assert isinstance(plain, ErrorReply) and plain.code is ErrorCode.BAD_REQUEST, plain
    # hints without a deadline say "none": judged against --max-wait-ms (an idle server admits), then parsed
    assert isinstance(no_deadline, ErrorReply) and no_deadline.code is ErrorCode.BAD_REQUEST, no_deadline
    assert DEADLINE_HEADER not in no_deadline.message, "the header was valid; the body is what failed"


def test_a_request_its_hints_admit_is_read_and_served(golden_server, frames_dir):
    client = PolicyClient(HttpTransport(golden_server.url, GOLDEN_TOKEN), "robot-hinted", timeout=120)
    try:
        result = client.infer(RecordedFrames(frames_dir).frame(1), seed=1, deadline_ms=600_000)
        refused = client.infer(RecordedFrames(frames_dir).frame(1), seed=1, deadline_ms=IMPOSSIBLE_MS)
    finally:
        client.close()
    assert isinstance(result.reply, InferReply), result.reply
    assert result.reply.chunk.request_id == result.request_id
    assert isinstance(refused.reply, ErrorReply) and refused.reply.code is ErrorCode.OVERLOADED
    assert refused.reply.request_id == refused.request_id


class Recording:
    """A transport that keeps what it was given (the server side is tested above, for real)."""

    def __init__(self):
        self.calls: list[tuple[bytes, RequestHints | None]] = []

    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes:
        self.calls.append((payload, hints))
        return encode_error(ErrorReply(ErrorCode.OVERLOADED, "busy", None, 100))

    def metadata(self, timeout: float) -> bytes:
        raise AssertionError("not asked")

    def close(self) -> None:
        pass


@pytest.mark.parametrize("deadline_ms", [250.0, None])
def test_policy_client_hints_repeat_the_payload(frames_dir, deadline_ms):
    recording = Recording()
    PolicyClient(recording, "robot-r").infer(RecordedFrames(frames_dir).frame(0), seed=3, deadline_ms=deadline_ms)
    ((payload, hints),) = recording.calls
    request = decode_request(payload)
    assert hints == RequestHints(request.request_id, "robot-r", deadline_ms)
    assert (request.robot_id, request.deadline_ms) == ("robot-r", deadline_ms)


def test_a_request_refused_before_its_body_is_parsed_is_logged_with_its_hinted_ids(golden_server):
    import httpx

    from rise_serve.protocol.wire import REQUEST_ID_HEADER, ROBOT_ID_HEADER

    headers = {"authorization": "Bearer wrong", REQUEST_ID_HEADER: "hinted-7", ROBOT_ID_HEADER: "arm-hinted"}
    response = httpx.post(f"{golden_server.url}/v1/infer", content=b"\x93not msgpack", headers=headers, timeout=30)
    assert response.status_code == 401
    reply = decode_reply(response.content)
    assert reply.request_id == "hinted-7"  # the id the client will look for in the server's log
    assert "request_id=hinted-7 robot=arm-hinted unauthorized" in golden_server.log()
