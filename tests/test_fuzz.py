"""Fuzzing one real server over both transports: random mutations of valid requests and of the
malformed cases (tests/malformed.py), each answered with a structured reply, never a 500,
never `internal`, never silence; and a valid request is still answered afterwards.

Mutations are drawn from a fixed seed, so a failure reproduces; they touch the message's
structure (its first and last bytes, its fields), not the pixel data, so almost every case
is refused at once and the test takes seconds.
"""

from __future__ import annotations

import random

import httpx
import msgpack
import numpy as np
import pytest
import zenoh
from helpers import GOLDEN_PREFIX, GOLDEN_TOKEN, downscaled
from malformed import cases, leaks_internals

from rise_serve.protocol.frames import RGBD
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.wire import CONTENT_TYPE, ErrorCode, ErrorReply, InferReply, InferRequest, decode_reply
from rise_serve.protocol.wire import encode_request as encode
from rise_serve.protocol.zenoh_config import zenoh_config

CASES_PER_TRANSPORT = 40
ODD_VALUES = (None, True, -1, 0, 2**63, -(2**63), 1e308, -0.0, float("nan"), "", "x" * 300, b"", b"\0" * 64,
              [], [1.5] * 5, {}, {"v": 1})  # fmt: skip


@pytest.fixture(scope="module")
def tiny(frames_dir) -> RGBD:
    return downscaled(RecordedFrames(frames_dir).frame(1), 8)


def mutations(frame: RGBD, rng: random.Random, count: int) -> list[bytes]:
    valid = encode(InferRequest("fuzz", "robot-fuzz", frame, seed=1, deadline_ms=60_000))
    valid_seeds = [valid, encode(InferRequest("fuzz", "robot-fuzz", frame, seed=1), "png", "png")]
    malformed_seeds = [payload for payload, _ in cases(frame).values()]
    out = []
    for _ in range(count):
        # half from the valid requests, whatever the number of malformed cases: those grow, and would
        # otherwise leave few mutations that get past the first check
        base = rng.choice(valid_seeds if rng.random() < 0.5 else malformed_seeds)
        out.append(rng.choice((_flip, _cut, _field, _image_field, _splice))(base, rng))
    return out


def _flip(data: bytes, rng: random.Random) -> bytes:
    """A few bytes of the envelope (the head or the tail, where the fields are) set at random."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        span = min(len(out), 200)
        at = rng.randrange(span) if rng.random() < 0.5 else len(out) - 1 - rng.randrange(span)
        out[at] = rng.randrange(256)
    return bytes(out)


def _cut(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(len(data))]


def _splice(data: bytes, rng: random.Random) -> bytes:
    return data + bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))


def _decoded(data: bytes) -> dict | None:
    try:
        message = msgpack.unpackb(data)
    except Exception:  # a seed that is not msgpack at all
        return None
    return message if isinstance(message, dict) else None


def _field(data: bytes, rng: random.Random) -> bytes:
    message = _decoded(data)
    if not message:
        return _flip(data, rng)
    message[rng.choice(sorted(message, key=str))] = rng.choice(ODD_VALUES)
    return msgpack.packb(message, use_bin_type=True)


def _image_field(data: bytes, rng: random.Random) -> bytes:
    message = _decoded(data)
    image = message.get(rng.choice(("color", "depth"))) if message else None
    if not isinstance(image, dict):
        return _field(data, rng)
    image[rng.choice(("encoding", "dtype", "shape", "data"))] = rng.choice(ODD_VALUES)
    return msgpack.packb(message, use_bin_type=True)


def _http(server, payload: bytes) -> ErrorReply | InferReply:
    response = httpx.post(
        f"{server.url}/v1/infer",
        content=payload,
        headers={"authorization": f"Bearer {GOLDEN_TOKEN}", "content-type": CONTENT_TYPE},
        timeout=120,
    )
    assert response.status_code != 500 and response.headers["content-type"] == CONTENT_TYPE, response.text[:200]
    return decode_reply(response.content)


def _zenoh(session: zenoh.Session, payload: bytes) -> ErrorReply | InferReply:
    replies = list(session.get(f"{GOLDEN_PREFIX}/infer", payload=payload, attachment=GOLDEN_TOKEN.encode(),
                               timeout=120))  # fmt: skip
    assert len(replies) == 1, f"{len(replies)} replies"
    sample = replies[0].ok if replies[0].ok is not None else replies[0].err
    return decode_reply(sample.payload.to_bytes())


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_random_mutations_get_structured_answers(golden_server, tiny, transport):
    rng = random.Random(f"rise-fuzz-{transport}")
    session = zenoh.open(zenoh_config("client", connect=[golden_server.zenoh_endpoint]))
    try:
        call = (lambda p: _http(golden_server, p)) if transport == "http" else (lambda p: _zenoh(session, p))
        codes: list[str] = []
        for i, payload in enumerate(mutations(tiny, rng, CASES_PER_TRANSPORT)):
            reply = call(payload)
            if isinstance(reply, ErrorReply):
                assert reply.code is not ErrorCode.INTERNAL, f"case {i}: {reply.message}"
                assert reply.message and leaks_internals(reply.message) == [], f"case {i}: {reply.message!r}"
                codes.append(reply.code.value)
            else:
                assert np.isfinite(reply.chunk.actions).all()
                codes.append("ok")
        good = call(encode(InferRequest("after", "robot-fuzz", tiny, seed=2)))
    finally:
        session.close()
    assert isinstance(good, InferReply), good
    assert len(set(codes)) >= 2, f"the mutations exercised one outcome only: {codes}"
