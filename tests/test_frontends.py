"""Server front-ends: their options, the openpi codec against openpi's own (a taken port: test_cli_mistakes.py)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from rise_serve.protocol.wire import ErrorCode, ProtocolError
from rise_serve.server.config import ServeConfig
from rise_serve.server.frontends import FRONTENDS
from rise_serve.server.frontends.openpi_codec import packb, unpackb


def test_every_front_end_is_registered_and_the_websocket_is_off_by_default():
    assert list(FRONTENDS) == ["http", "zenoh", "websocket"]
    assert ServeConfig().websocket is None


def test_front_end_options_are_validated():
    with pytest.raises(ValueError, match="--http and --websocket need a port each"):
        ServeConfig(http="127.0.0.1:8000", websocket="0.0.0.0:8000")
    with pytest.raises(ValueError, match="HOST:PORT"):
        ServeConfig(websocket="8001")
    with pytest.raises(ValueError, match="nothing to serve on"):
        ServeConfig(http=None, zenoh=False)
    only_openpi = ServeConfig(http=None, zenoh=False, websocket="127.0.0.1:8001")
    assert only_openpi.websocket == "127.0.0.1:8001"


VALUES = {
    "image": np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3),
    "depth": np.arange(20, dtype=">u2").reshape(4, 5),  # byte order travels in the dtype string
    "actions": np.linspace(-1, 1, 200, dtype=np.float32).reshape(20, 10),
    "mask": np.array([True, False]),
    "empty": np.zeros((0, 3), np.float64),
    "scalar": np.float32(0.25),
    "count": np.int64(-7),
    "nested": {"list": [1, "two", 3.0], "text": "ok"},
}


def assert_same(got, want) -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want)
        for key in want:
            assert_same(got[key], want[key])
    elif isinstance(want, np.ndarray | np.generic):
        assert type(got) is type(want) and got.dtype == want.dtype and np.array_equal(got, want)
    else:
        assert got == want


def test_our_codec_and_openpis_read_each_other():
    openpi = pytest.importorskip("openpi_client.msgpack_numpy", reason="pip install --no-deps openpi-client==0.1.2")
    assert_same(unpackb(openpi.packb(VALUES)), VALUES)
    assert_same(openpi.unpackb(packb(VALUES)), VALUES)
    image = unpackb(openpi.packb(VALUES))["image"]
    assert not image.flags.writeable, "a view of the received frame, not a copy"


def marked(**fields) -> bytes:
    array = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [2]}
    array.update({key.encode(): value for key, value in fields.items()})
    return msgpack.packb({"x": array}, use_bin_type=True)


def scalar(data, dtype: str) -> bytes:
    return msgpack.packb({"x": {b"__npgeneric__": True, b"data": data, b"dtype": dtype}}, use_bin_type=True)


@pytest.mark.parametrize(
    ("frame", "says"),
    [
        (marked(dtype="|O"), "not accepted"),  # objects would mean pickle
        (marked(dtype="c16"), "not accepted"),
        (marked(dtype=None), "dtype"),
        (marked(dtype="no-such-type"), "dtype"),
        (marked(shape=[3]), "does not make"),
        (marked(shape=[-2]), "non-negative"),
        (marked(data="text"), "does not make"),
        (b"\xc1", "not one complete msgpack message"),
        (scalar(1000, "|i1"), "does not fit"),
        (scalar(-1, "<u2"), "does not fit"),
        (scalar([1, 2], "<f4"), "must be a number"),
        (scalar(1.5, "|O"), "not accepted"),
    ],
)
def test_bad_frames_are_bad_requests(frame, says):
    with pytest.raises(ProtocolError) as caught:
        unpackb(frame)
    assert caught.value.code is ErrorCode.BAD_REQUEST and says in caught.value.message


def test_a_websocket_front_end_that_cannot_listen_holds_nothing():
    """open_frontends never stops a front-end whose listen() failed: it must not have made its event loop yet."""
    import gc
    import socket
    import warnings

    from rise_serve.server.frontends.websocket_frontend import WebSocketFrontEnd
    from rise_serve.server.listeners import ListenError

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        frontend = WebSocketFrontEnd(f"127.0.0.1:{busy.getsockname()[1]}", 1 << 20)
        with pytest.raises(ListenError):
            frontend.listen()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        del frontend
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], [str(w.message) for w in caught]


def test_a_peers_value_is_described_not_echoed_whole():
    # a 100 000-entry shape or a 1 MB dtype string came back in full (their Python repr)
    for frame in (marked(shape=[-1] * 100_000), marked(dtype="x" * (1 << 20))):
        with pytest.raises(ProtocolError) as caught:
            unpackb(frame)
        message = caught.value.message
        assert caught.value.code is ErrorCode.BAD_REQUEST and len(message) < 200, message[:300]
