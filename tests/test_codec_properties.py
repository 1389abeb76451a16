"""Property tests of the wire codec (hypothesis): what is encoded decodes to the same values,
and nothing a peer can send makes the decoder fail other than with a ProtocolError."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from helpers import model_metadata
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rise_serve.protocol.fields import describe
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.scene import Scene
from rise_serve.protocol.wire import (
    ActionChunk,
    ErrorCode,
    ErrorReply,
    InferReply,
    InferRequest,
    ProtocolError,
    ServerTimings,
    decode_reply,
    encode_error,
    encode_reply,
    encode_request,
    parse_request,
)

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ids = st.text(min_size=1, max_size=128).filter(str.isprintable)  # the wire's ids: no control characters


@st.composite
def requests(draw) -> tuple[InferRequest, str, str]:
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    color = draw(hnp.arrays(np.uint8, (h, w, 3)))
    depth = draw(hnp.arrays(np.uint16, (h, w)))
    fx, fy = (draw(st.floats(1e-3, 1e5)) for _ in range(2))
    cx, cy = (draw(st.floats(-1e4, 1e4)) for _ in range(2))
    frame = RGBD(
        color=color,
        depth=depth,
        intrinsics=Intrinsics(fx, fy, cx, cy),
        depth_scale=draw(st.floats(1e-6, 1.0)),
        capture_time=draw(finite),
    )
    noise = draw(
        st.none() | hnp.arrays(np.float32, (20, 10), elements=st.floats(-100, 100, width=32, allow_subnormal=False))
    )
    request = InferRequest(
        request_id=draw(ids),
        robot_id=draw(ids),
        frame=frame,
        seed=draw(st.none() | st.integers(0, 2**63 - 1)),
        noise=noise,
        deadline_ms=draw(st.none() | st.floats(1e-3, 1e9)),
        want=draw(st.sampled_from([(), ("scene",)])),
    )
    return request, draw(st.sampled_from(["raw", "png"])), draw(st.sampled_from(["raw", "png"]))


@SETTINGS
@given(requests())
def test_a_request_decodes_to_what_was_encoded(case):
    request, color_encoding, depth_encoding = case
    decoded = parse_request(encode_request(request, color_encoding, depth_encoding)).decode()
    sent, got = request.frame, decoded.frame
    assert (decoded.request_id, decoded.robot_id) == (request.request_id, request.robot_id)
    np.testing.assert_array_equal(got.color, sent.color)  # raw and png are lossless
    np.testing.assert_array_equal(got.depth, sent.depth)
    assert got.depth.dtype == np.uint16 and got.color.dtype == np.uint8
    assert got.intrinsics == sent.intrinsics and got.depth_scale == sent.depth_scale
    assert got.capture_time == sent.capture_time
    assert decoded.seed == request.seed and decoded.deadline_ms == request.deadline_ms
    assert decoded.want == request.want
    if request.noise is None:
        assert decoded.noise is None
    else:
        np.testing.assert_array_equal(decoded.noise, request.noise)


@SETTINGS
@given(requests())
def test_a_request_is_packed_exactly_as_msgpack_packs_it(case):
    """The one-copy encoder writes the bytes msgpack writes for the same message."""
    request, color_encoding, depth_encoding = case
    fast = encode_request(request, color_encoding, depth_encoding)
    message = msgpack.unpackb(fast, raw=False)
    assert msgpack.packb(message, use_bin_type=True) == fast
    if color_encoding == "raw":
        assert message["color"]["data"] == request.frame.color.tobytes()


@SETTINGS
@given(
    actions=hnp.arrays(np.float32, (20, 10), elements=st.floats(-10, 10, width=32)),
    tokens=st.integers(0, 100),
    queue=st.floats(0, 1e6),
    batch=st.integers(1, 64),
)
def test_a_reply_decodes_to_what_was_encoded(actions, tokens, queue, batch):
    layout = ("x", "y", "z", "r00", "r01", "r02", "r10", "r11", "r12", "width")
    chunk = ActionChunk("r-1", "model", actions, layout, num_tokens=tokens)
    reply = InferReply(chunk=chunk, timings=ServerTimings(queue_wait=queue, batch_size=batch), server_send_time=1.5)
    decoded = decode_reply(encode_reply(reply))
    assert isinstance(decoded, InferReply)
    np.testing.assert_array_equal(decoded.chunk.actions, actions)
    assert decoded.chunk.layout == layout and decoded.chunk.num_tokens == tokens
    assert decoded.timings == reply.timings and decoded.server_send_time == 1.5


@SETTINGS
@given(n=st.integers(0, 300), cells=st.integers(0, 40), size=st.floats(1e-3, 1.0), data=st.data())
def test_a_scene_decodes_to_what_was_encoded(n, cells, size, data):
    points = data.draw(hnp.arrays(np.float32, (n, 3), elements=st.floats(-2, 2, width=32)))
    colors = data.draw(hnp.arrays(np.uint8, (n, 3)))
    token_cells = data.draw(hnp.arrays(np.int32, (cells, 3), elements=st.integers(-(2**31), 2**31 - 1)))
    layout = ("x", "y", "z", "r00", "r01", "r02", "r10", "r11", "r12", "width")
    chunk = ActionChunk("r-1", "model", np.zeros((20, 10), np.float32), layout)
    decoded = decode_reply(encode_reply(InferReply(chunk=chunk, scene=Scene(points, colors, token_cells, size))))
    assert isinstance(decoded, InferReply) and decoded.scene is not None
    for got, sent in zip(
        (decoded.scene.points, decoded.scene.colors, decoded.scene.token_cells),
        (points, colors, token_cells),
        strict=True,
    ):
        assert got.dtype == sent.dtype
        np.testing.assert_array_equal(got, sent)
    assert decoded.scene.cell_size == size
    assert decode_reply(encode_reply(InferReply(chunk=chunk))).scene is None


@SETTINGS
@given(
    code=st.sampled_from(list(ErrorCode)),
    message=st.text(max_size=300),
    retry=st.none() | st.integers(0, 10**9),
    request_id=st.none() | ids,
)
def test_an_error_decodes_to_what_was_encoded(code, message, retry, request_id):
    error = ErrorReply(code=code, message=message, request_id=request_id, retry_after_ms=retry)
    assert decode_reply(encode_error(error)) == error


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | finite | st.floats() | st.text() | st.binary(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@SETTINGS
@given(msgpack_values)
def test_a_description_is_short_and_printable(value):
    text = describe(value)
    assert len(text) < 80 and text.isprintable() and "\\x" not in text and "b'" not in text


def _valid_message() -> dict:
    frame = RGBD(
        color=np.zeros((2, 2, 3), np.uint8), depth=np.ones((2, 2), np.uint16), intrinsics=Intrinsics(1, 1, 1, 1)
    )
    return msgpack.unpackb(encode_request(InferRequest("q", "r", frame, seed=0)))


@SETTINGS
@given(key=st.sampled_from(sorted({*_valid_message(), "want"})), value=msgpack_values)
def test_any_field_value_is_accepted_or_refused_with_a_protocol_error(key, value):
    message = _valid_message()
    message[key] = value
    try:
        parse_request(msgpack.packb(message, use_bin_type=True)).decode()
    except ProtocolError as err:
        assert err.code in (ErrorCode.BAD_REQUEST, ErrorCode.UNSUPPORTED_VERSION) and err.message


@SETTINGS
@given(st.binary(max_size=400))
def test_any_bytes_are_refused_with_a_protocol_error(data):
    try:
        parse_request(data)
    except ProtocolError as err:
        assert err.code in (ErrorCode.BAD_REQUEST, ErrorCode.UNSUPPORTED_VERSION)
    else:
        raise AssertionError("random bytes parsed as a request")


def test_describe_names_numbers_without_reprs():
    assert describe(True) == "true" and describe(1.0) == "the float 1" and describe(math.nan) == "the float nan"
    assert describe("ab\x1b[31m") == 'the string "ab?[31m"' and describe(b"\0" * 3) == "binary data (3 bytes)"


def _metadata_body(**extra) -> bytes:
    from rise_serve.protocol.wire import encode_metadata

    body = msgpack.unpackb(encode_metadata(model_metadata("demo", untrained=False)))
    return msgpack.packb({**body, **extra}, use_bin_type=True)


def test_metadata_from_a_newer_server_decodes_without_its_new_fields():
    from rise_serve.protocol.wire import decode_metadata

    # protocol.md: decoders ignore fields they do not know (fields are added within version 1)
    metadata = decode_metadata(_metadata_body(fleet_zone="eu-1", max_batch=8))
    assert metadata.model_name == "demo" and metadata.horizon == 20 and len(metadata.action_layout) == 10


def test_a_metadata_error_with_a_code_this_version_does_not_know_reads_as_internal():
    from rise_serve.protocol.wire import decode_metadata

    newer = msgpack.packb({"v": 1, "type": "error", "code": "quota_exceeded", "message": "ask later"})
    with pytest.raises(ProtocolError) as caught:  # not a bare ValueError from the enum
        decode_metadata(newer)
    assert caught.value.code is ErrorCode.INTERNAL and caught.value.message == "ask later"


def test_a_complete_message_with_a_number_as_map_key_is_named_as_such():
    body = msgpack.packb({"v": 1, "type": "infer", 7: "seven"})
    with pytest.raises(ProtocolError) as caught:
        parse_request(body)
    assert caught.value.code is ErrorCode.BAD_REQUEST
    assert caught.value.message == "every msgpack map key must be a string"
    with pytest.raises(ProtocolError) as cut:  # a message cut short is what the other wording is for
        parse_request(msgpack.packb({"v": 1, "type": "infer", "x": "seven"})[:-3])
    assert cut.value.message == "the body is not one complete msgpack message"


def test_a_string_that_is_not_utf8_and_a_message_of_too_many_values_are_named_as_such():
    not_utf8 = msgpack.packb({"v": 1, "type": "infer", "robot_id": "r"}).replace(b"\xa1r", b"\xa1\xff")
    too_many = msgpack.packb({"v": 1, "type": "infer", "extra": list(range(20_000))})
    for body, words in ((not_utf8, "UTF-8"), (too_many, "more than 10000 msgpack values")):
        with pytest.raises(ProtocolError) as caught:
            parse_request(body)
        assert caught.value.code is ErrorCode.BAD_REQUEST and words in caught.value.message, caught.value.message


def test_an_extension_value_is_not_described_as_an_array():
    assert describe(msgpack.ExtType(5, b"ab")) == "a msgpack extension value (type 5)"
