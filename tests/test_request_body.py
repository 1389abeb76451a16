"""A request's parts: the same bytes as msgpack.packb of the message, joined or in pieces, with
the images left as views of the frame until they are sent."""

from __future__ import annotations

import gc
import sys

import msgpack
import numpy as np
import pytest

from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.request_body import pack_message
from rise_serve.protocol.wire import InferRequest, encode_request, encode_request_body, request_message


def frame(height: int = 360, width: int = 640) -> RGBD:
    rng = np.random.default_rng(height)
    return RGBD(
        color=rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        depth=rng.integers(0, 4000, (height, width), dtype=np.uint16),
        intrinsics=Intrinsics(500.0, 500.0, width / 2, height / 2),
        depth_scale=0.001,
    )


def test_joined_parts_are_exactly_what_msgpack_packs():
    request = InferRequest("r-1", "robot", frame(), seed=4, deadline_ms=250.0)
    message = request_message(request)
    plain = {k: ({**v, "data": bytes(v["data"])} if k in ("color", "depth") else v) for k, v in message.items()}
    assert encode_request_body(request).join() == msgpack.packb(plain, use_bin_type=True)
    assert encode_request(request) == encode_request_body(request).join()


def test_raw_images_stay_views_of_the_frame_until_sent():
    rgbd = frame()
    views = [p for p in encode_request_body(InferRequest("r-1", "robot", rgbd)).parts if isinstance(p, memoryview)]
    assert len(views) == 2
    assert np.shares_memory(np.frombuffer(views[0], np.uint8), rgbd.color)
    assert np.shares_memory(np.frombuffer(views[1], np.uint8), rgbd.depth)


@pytest.mark.parametrize("chunk_bytes", [1, 1000, 1 << 16, 1 << 18, 10 << 20])
def test_pieces_add_up_to_the_message(chunk_bytes):
    body = encode_request_body(InferRequest("r-1", "robot", frame(120, 200) if chunk_bytes == 1 else frame()))
    pieces = list(body.chunks(chunk_bytes))
    assert b"".join(pieces) == body.join() and body.size == len(body.join())
    assert all(type(piece) is bytes for piece in pieces)  # what a socket writer takes without another join
    image_bytes = sum(len(p) for p in body.parts if isinstance(p, memoryview))
    assert max(len(p) for p in pieces) <= max(chunk_bytes, len(body.join()) - image_bytes)


def test_small_binary_values_are_packed_not_kept_as_views():
    body = pack_message({"a": b"x" * 100, "b": {"c": bytes(1 << 16)}})
    assert [isinstance(p, memoryview) for p in body.parts].count(True) == 1  # only the 64 KiB value
    assert body.join() == msgpack.packb({"a": b"x" * 100, "b": {"c": bytes(1 << 16)}}, use_bin_type=True)


def test_an_encoded_request_keeps_no_hold_on_the_frame():
    """Once the body (or the joined bytes) is gone, nothing waits for a garbage collection to let
    the frame go (a recursive packing closure once kept its views in a reference cycle)."""
    rgbd = frame()
    color = rgbd.color
    alone = sys.getrefcount(color)
    gc.disable()
    try:
        encode_request(InferRequest("r-1", "robot", rgbd))
        after_bytes = sys.getrefcount(color)
        body = encode_request_body(InferRequest("r-1", "robot", rgbd))
        while_held = sys.getrefcount(color)
        del body
        after_body = sys.getrefcount(color)
    finally:
        gc.enable()
    assert (after_bytes, after_body) == (alone, alone) and while_held > alone
