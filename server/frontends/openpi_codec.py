"""openpi's wire format: msgpack in which numpy values are marked maps (openpi_client.msgpack_numpy).

Written from the format, not from openpi's code. An array is the map
`{b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": <numpy dtype str>, b"shape": [...]}`,
a numpy scalar `{b"__npgeneric__": True, b"data": <value>, b"dtype": <str>}` (the keys are
msgpack bin, i.e. bytes). Everything else is plain msgpack, so our own messages without arrays
(e.g. the metadata) are already valid frames. Only numeric and bool dtypes are accepted (never
objects, so never pickle); arrays decode as read-only views over the received frame.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from ...protocol.fields import describe
from ...protocol.wire import ErrorCode, ProtocolError

_ARRAY, _SCALAR = b"__ndarray__", b"__npgeneric__"
_KINDS = "biuf"  # bool, signed, unsigned, float


def packb(value: Any) -> bytes:
    return msgpack.packb(value, default=_mark, use_bin_type=True)


def unpackb(frame: bytes) -> Any:
    """The frame's value; ProtocolError(bad_request) when it is not msgpack or holds a bad array."""
    try:
        return msgpack.unpackb(frame, object_hook=_unmark, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except (msgpack.UnpackException, ValueError, TypeError):  # msgpack's wording does not help the sender
        message = "frame is not one complete msgpack message (openpi_client.msgpack_numpy.packb)"
        raise ProtocolError(ErrorCode.BAD_REQUEST, message) from None


def _mark(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic) and value.dtype.kind not in _KINDS:
        raise TypeError(f"{value.dtype} values are not sent over the wire")
    if isinstance(value, np.ndarray):
        return {_ARRAY: True, b"data": value.tobytes(), b"dtype": value.dtype.str, b"shape": list(value.shape)}
    if isinstance(value, np.generic):
        return {_SCALAR: True, b"data": value.item(), b"dtype": value.dtype.str}
    raise TypeError(f"cannot pack {type(value).__name__}")


def _unmark(value: dict) -> Any:
    if _ARRAY in value:
        return _array(value)
    if _SCALAR in value:
        return _scalar(value)
    return value


def _scalar(value: dict) -> np.generic:
    dtype, data = _dtype(value), value.get(b"data")
    if not isinstance(data, bool | int | float):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"a numpy scalar's data must be a number, got {type(data).__name__}")
    try:
        return dtype.type(data)
    except (OverflowError, ValueError):  # 2**70 or NaN as an integer
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"scalar {describe(data)} does not fit dtype {dtype}") from None


def _dtype(value: dict) -> np.dtype:
    name = value.get(b"dtype")
    try:
        if not isinstance(name, str):
            raise TypeError(name)
        dtype = np.dtype(name)
    except TypeError:
        message = f"array dtype {describe(name)} is not a numpy dtype string"
        raise ProtocolError(ErrorCode.BAD_REQUEST, message) from None
    if dtype.kind not in _KINDS:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"arrays of dtype {dtype} are not accepted: send numbers")
    return dtype


def _array(value: dict) -> np.ndarray:
    dtype, shape, data = _dtype(value), value.get(b"shape"), value.get(b"data")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"array shape must be non-negative integers, got {describe(shape)}")
    if not isinstance(data, bytes) or len(data) != math.prod(shape) * dtype.itemsize:
        size = len(data) if isinstance(data, bytes) else type(data).__name__
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"array data ({size} bytes) does not make {shape} {dtype}")
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError:  # numpy sizes every dimension, zeros apart: [2**40, 0, 2**40] is too big
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"array shape {shape} is too large for an array") from None
