"""Image payload encodings for the wire: raw bytes, PNG (lossless, 8 or 16 bit) or JPEG (colour only)."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

COLOR_ENCODINGS = ("raw", "png", "jpeg")
DEPTH_ENCODINGS = ("raw", "png")


def as_uint16(array: np.ndarray) -> np.ndarray:
    """A 16-bit depth image as uint16: PIL may hand 16-bit PNGs back as int32 ("I" mode)."""
    if array.dtype == np.uint16:
        return array
    if array.dtype.kind not in "iu" or array.min() < 0 or array.max() > 65535:
        raise ValueError(f"not a 16-bit depth image (dtype {array.dtype})")
    return array.astype(np.uint16)


def encode_image(array: np.ndarray, encoding: str, jpeg_quality: int = 90) -> bytes:
    """uint8 [H, W, 3] or uint16 [H, W] -> bytes in `encoding`."""
    if encoding == "raw":
        return np.ascontiguousarray(array).tobytes()
    buffer = io.BytesIO()
    if encoding == "png":
        # compress_level 1: most of the size reduction for a fraction of the default's time
        Image.fromarray(array).save(buffer, format="PNG", compress_level=1)
    elif encoding == "jpeg":
        if array.dtype != np.uint8 or array.ndim != 3:
            raise ValueError("jpeg is only for uint8 colour images; send depth raw or png")
        Image.fromarray(array).save(buffer, format="JPEG", quality=jpeg_quality)
    else:
        raise ValueError(f"unknown image encoding {encoding!r}")
    return buffer.getvalue()


def decode_image(data: bytes, encoding: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of `encode_image`; raw decodes as a zero-copy read-only view of `data`."""
    dtype = np.dtype(dtype)
    if encoding == "raw":
        expected = int(np.prod(shape)) * dtype.itemsize
        if len(data) != expected:
            raise ValueError(f"raw image holds {len(data)} bytes, {shape} {dtype} needs {expected}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if encoding not in ("png", "jpeg"):
        raise ValueError(f"unknown image encoding {encoding!r}")
    with Image.open(io.BytesIO(data)) as img:
        img.load()
        array = np.asarray(img.convert("RGB")) if dtype == np.uint8 else as_uint16(np.asarray(img))
    if array.shape != tuple(shape):
        raise ValueError(f"decoded image is {array.shape}, the message says {tuple(shape)}")
    return array
