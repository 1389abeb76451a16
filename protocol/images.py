"""Image payload encodings for the wire: raw bytes, PNG (lossless, 8 or 16 bit) or JPEG (colour only).

Decoding is strict (docs/protocol.md): a PNG must be 8-bit RGB for colour or 16-bit greyscale
for depth, a JPEG must be 3-channel colour, and the image's own header must give the size the
message declares. The header is checked before any pixel is decoded, so a few bytes that
claim a 30000x30000 image cost nothing, and what is decoded is bounded by the declared shape.
"""

from __future__ import annotations

import io
import struct

import numpy as np
from PIL import Image, UnidentifiedImageError

COLOR_ENCODINGS = ("raw", "png", "jpeg")
DEPTH_ENCODINGS = ("raw", "png")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# IHDR (bit depth, colour type) each array kind must have: 8-bit truecolour, 16-bit greyscale
_PNG_KIND = {"uint8": (8, 2), "uint16": (16, 0)}
_PNG_COLOUR_TYPES = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale + alpha", 6: "RGBA"}


class ImageDecodeError(ValueError):
    """The image data cannot be the array the message declares; the message says why."""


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


def check_header(data: bytes | memoryview, encoding: str, dtype: np.dtype, shape: tuple[int, ...]) -> None:
    """Raise ImageDecodeError unless `data`'s own header says it is an image of `shape` and `dtype`.

    Reads the header only (no pixel is decoded), so it costs microseconds whatever the data claims.
    """
    dtype = np.dtype(dtype)
    if encoding == "raw":
        expected = int(np.prod(shape)) * dtype.itemsize
        if len(data) != expected:
            raise ImageDecodeError(f"raw image holds {len(data)} bytes, {list(shape)} {dtype.name} needs {expected}")
        return
    height, width = shape[:2]
    if encoding == "png":
        _check_png_header(data, dtype, width, height)
        return
    if encoding != "jpeg":
        raise ImageDecodeError(f"unknown image encoding {encoding!r}")
    if dtype != np.uint8:
        raise ImageDecodeError("jpeg is only for uint8 colour images")
    with _open(data, encoding) as image:
        _check_opened(image, encoding, width, height)


def decode_image(data: bytes | memoryview, encoding: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of `encode_image`; raw decodes as a zero-copy read-only view of `data`.

    Raises ImageDecodeError when the data is not an image of exactly `shape` and `dtype`; the
    header is checked first, so what is decoded is bounded by `shape`.
    """
    dtype = np.dtype(dtype)
    check_header(data, encoding, dtype, shape)
    if encoding == "raw":
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    with _open(data, encoding) as image:
        _check_opened(image, encoding, shape[1], shape[0])
        try:
            image.load()  # bounded: the header's size equals the declared shape
        except (OSError, ValueError, EOFError, SyntaxError):
            # the library's exception says nothing a sender can act on (and is not protocol wording)
            raise ImageDecodeError(
                f"the {encoding} data is damaged or cut short: send the whole encoded image"
            ) from None
        array = np.asarray(image)
    array = as_uint16(array) if dtype == np.uint16 else array
    if array.shape != tuple(shape) or array.dtype != dtype:
        got = f"{list(array.shape)} {array.dtype.name}"
        raise ImageDecodeError(f"decoded a {got} image, the message says {list(shape)} {dtype.name}")
    return array


def _check_opened(image: Image.Image, encoding: str, width: int, height: int) -> None:
    if image.size != (width, height):
        raise ImageDecodeError(
            f"the {encoding} image is {image.size[0]}x{image.size[1]} pixels, the message says {width}x{height}"
        )
    if encoding == "jpeg" and image.mode != "RGB":
        raise ImageDecodeError(f"a jpeg colour image must have 3 colour channels, this one is {image.mode}")


def _open(data: bytes | memoryview, encoding: str) -> Image.Image:
    # formats=: only the labelled format is tried, so a JPEG labelled png is refused, not converted
    try:
        return Image.open(io.BytesIO(data), formats=[encoding.upper()])
    except Image.DecompressionBombError:
        raise ImageDecodeError(f"the {encoding} header declares an image far larger than any allowed") from None
    except (UnidentifiedImageError, OSError, ValueError, EOFError, SyntaxError):
        raise ImageDecodeError(f"the data is not a readable {encoding} image") from None


def _check_png_header(data: bytes | memoryview, dtype: np.dtype, width: int, height: int) -> None:
    """Size, bit depth and colour type from the IHDR chunk, before PIL looks at the data."""
    head = bytes(data[:26])
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ImageDecodeError("the data is not a png image")
    got_width, got_height, bits, colour = struct.unpack(">IIBB", head[16:26])
    if (got_width, got_height) != (width, height):
        raise ImageDecodeError(
            f"the png header says {got_width}x{got_height} pixels, the message says {width}x{height}; "
            "nothing was decoded"
        )
    if dtype.name not in _PNG_KIND:
        raise ImageDecodeError(f"png carries uint8 colour or uint16 depth, not {dtype.name}")
    want_bits, want_colour = _PNG_KIND[dtype.name]
    if (bits, colour) != (want_bits, want_colour):
        got = f"{bits}-bit {_PNG_COLOUR_TYPES.get(colour, f'colour type {colour}')}"
        want = "8-bit RGB (colour)" if dtype == np.uint8 else "16-bit greyscale (depth)"
        raise ImageDecodeError(f"the png is {got}; this field must be {want}, sent as is and not converted")
