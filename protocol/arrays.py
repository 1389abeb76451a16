"""Arrays on the wire: a map {"dtype", "shape", "data"} of little-endian numeric data (docs/protocol.md).

Decoding returns a read-only `numpy.frombuffer` view of the received bytes (no copy) and
raises `FieldError` naming the field; the message codecs (`wire`, `scene`) turn that into
their `bad_request`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .fields import FieldError, describe, is_int

__all__ = ["ARRAY_DTYPES", "pack_array", "unpack_array"]

# Little-endian numeric dtypes (numpy's dtype strings); nothing else is ever unpacked.
ARRAY_DTYPES = tuple(
    np.dtype(t).str for t in ("uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float32", "float64")
)


def pack_array(array: np.ndarray) -> dict[str, Any]:
    array = np.ascontiguousarray(array)
    if array.dtype.str not in ARRAY_DTYPES:
        raise ValueError(f"arrays of dtype {array.dtype} are not sent over the wire (only {ARRAY_DTYPES})")
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def unpack_array(value: Any, name: str) -> np.ndarray:
    if not isinstance(value, dict) or not {"dtype", "shape", "data"} <= set(value):
        raise FieldError(f"{name} must be an array map with dtype, shape and data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype, str) or dtype not in ARRAY_DTYPES:
        raise FieldError(f"{name}.dtype must be one of {', '.join(ARRAY_DTYPES)}, got {describe(dtype)}")
    if not isinstance(shape, list) or len(shape) > 8 or not all(is_int(d) and 0 <= d < 2**31 for d in shape):
        raise FieldError(f"{name}.shape must be a list of non-negative integers")
    if not isinstance(data, bytes | memoryview):
        raise FieldError(f"{name}.data must be binary, got {describe(data)}")
    dt = np.dtype(dtype)
    if len(data) != math.prod(shape) * dt.itemsize:
        raise FieldError(f"{name}: {len(data)} bytes do not make {shape} {dt.name}")
    try:
        return np.frombuffer(data, dtype=dt).reshape(shape)
    except ValueError:  # numpy sizes every dimension, zeros apart: [2**31 - 1, 0, 2**31 - 1] is too big
        raise FieldError(f"{name}.shape {shape} is too large for an array") from None
