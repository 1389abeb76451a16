"""The view-keeping msgpack unpacker agrees with msgpack itself, and copies no big binary value."""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rise_serve.protocol import msgpack_views
from rise_serve.protocol.msgpack_views import BIG, MAX_ITEMS, unpack

values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text() | st.binary(max_size=300),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=5),
    max_leaves=25,
)


def plain(value):
    """`value` with memoryviews as bytes, to compare with what msgpack returns."""
    if isinstance(value, memoryview):
        return bytes(value)
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value


def same(a, b) -> bool:
    return msgpack.packb(plain(a)) == msgpack.packb(b)  # NaN-safe equality


@settings(max_examples=300, deadline=None)
@given(values)
def test_it_unpacks_what_msgpack_unpacks(value):
    packed = msgpack.packb(value, use_bin_type=True)
    assert same(unpack(packed), msgpack.unpackb(packed, raw=False, strict_map_key=False))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 199))
def test_it_refuses_what_msgpack_refuses(data, cut):
    for payload in (data, msgpack.packb({"a": data, "b": [1, 2]})[:cut]):
        try:
            expected = msgpack.unpackb(payload, raw=False)
        except (ValueError, msgpack.UnpackException, TypeError):
            with pytest.raises(ValueError):
                unpack(payload)
        else:
            if not (isinstance(expected, dict) and any(not isinstance(k, str) for k in expected)):
                assert same(unpack(payload), expected)


def test_big_binary_values_are_views_of_the_payload():
    pixels = bytes(range(256)) * (BIG // 256 + 1)
    payload = msgpack.packb({"v": 1, "color": {"data": pixels, "shape": [1, 2]}, "tail": b"small"})
    message = unpack(payload)
    data = message["color"]["data"]
    assert isinstance(data, memoryview) and data.readonly and bytes(data) == pixels
    assert data.obj is payload, "no copy: a view into the received bytes"
    assert message["tail"] == b"small" and message["color"]["shape"] == [1, 2]


def test_hostile_sizes_are_refused_cheaply():
    many = msgpack.packb([None] * (MAX_ITEMS + 1))
    with pytest.raises(ValueError, match="more than"):
        unpack(b"\x81\xa1a" + many)  # {"a": [nil x 10001]}
    with pytest.raises(ValueError, match="truncated"):
        unpack(b"\x81\xa1a\xdd\xff\xff\xff\xff")  # an array claiming 2^32 - 1 items
    with pytest.raises(ValueError):
        unpack(msgpack.packb({"a": 1}) + b"\x00")
    assert msgpack_views.unpack(msgpack.packb({"a": 1})) == {"a": 1}
