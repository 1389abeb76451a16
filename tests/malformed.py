"""Malformed requests a careless or hostile client could send, built from a valid frame.

Each builder returns the msgpack bytes of an infer request that must be refused with a
structured 4xx (bad_request, unsupported_version or payload_too_large; empty_workspace for
absurd-but-finite intrinsics that point away from the workspace), never `internal`, never a
500 page, never silence. Used by the bad-input tests and the fuzz test.
"""

from __future__ import annotations

import io
import re
import struct
import zlib

import msgpack
import numpy as np
from PIL import Image

from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.wire import ErrorCode, InferRequest, encode_request


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_claiming(width: int, height: int, bits: int = 8, colour: int = 2, idat: bytes = b"") -> bytes:
    """A PNG whose header declares width x height; `idat` is its (possibly useless) pixel data."""
    header = struct.pack(">IIBBBBB", width, height, bits, colour, 0, 0, 0)
    body = idat or zlib.compress(b"\0" * 16)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", header) + png_chunk(b"IDAT", body) + png_chunk(b"IEND", b"")


def zlib_bomb(width: int, height: int, mebibytes: int) -> bytes:
    """A PNG claiming width x height whose IDAT inflates to `mebibytes` MiB of zeros (~1000:1)."""
    squeeze = zlib.compressobj(9)
    block = b"\0" * (1 << 20)
    data = b"".join(squeeze.compress(block) for _ in range(mebibytes)) + squeeze.flush()
    return png_claiming(width, height, idat=data)


def encoded(array: np.ndarray, fmt: str, **options) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format=fmt, **options)
    return buffer.getvalue()


def message(frame: RGBD, request_id: str = "bad-1") -> dict:
    return msgpack.unpackb(encode_request(InferRequest(request_id, "robot-bad", frame, seed=0)))


def with_fields(frame: RGBD, **fields) -> bytes:
    body = message(frame)
    body.update(fields)
    return msgpack.packb(body, use_bin_type=True)


def image_map(encoding: str, dtype: str, shape: list[int], data: bytes) -> dict:
    return {"encoding": encoding, "dtype": dtype, "shape": shape, "data": data}


def with_intrinsics(frame: RGBD, **changes: float) -> bytes:
    k = {**vars(frame.intrinsics), **changes}
    moved = RGBD(color=frame.color, depth=frame.depth, intrinsics=Intrinsics(**k), depth_scale=frame.depth_scale)
    return encode_request(InferRequest("bad-k", "robot-bad", moved, seed=0))


def cases(frame: RGBD) -> dict[str, tuple[bytes, set[ErrorCode]]]:
    """name -> (payload, the codes that are a correct answer)."""
    h, w = frame.depth.shape
    bad = {ErrorCode.BAD_REQUEST}
    grey16 = np.zeros((h, w), np.uint16)
    colour = frame.color
    return {
        "png header claims 30000x30000 colour": (
            with_fields(frame, color=image_map("png", "|u1", [h, w, 3], png_claiming(30000, 30000))),
            bad,
        ),
        "png declared 30000x30000 colour": (
            with_fields(frame, color=image_map("png", "|u1", [30000, 30000, 3], png_claiming(30000, 30000))),
            bad,
        ),
        "png header claims 30000x30000 16-bit depth": (
            with_fields(frame, depth=image_map("png", "<u2", [h, w], png_claiming(30000, 30000, 16, 0))),
            bad,
        ),
        "zlib bomb claiming 16000x16000": (
            with_fields(frame, color=image_map("png", "|u1", [h, w, 3], zlib_bomb(16000, 16000, 64))),
            bad,
        ),
        "frame over the pixel limit": (
            with_fields(
                frame,
                color=image_map("png", "|u1", [8192, 8192, 3], png_claiming(8192, 8192)),
                depth=image_map("png", "<u2", [8192, 8192], png_claiming(8192, 8192, 16, 0)),
            ),
            {ErrorCode.PAYLOAD_TOO_LARGE},
        ),
        "jpeg of a quarter of the declared size": (
            with_fields(frame, color=image_map("jpeg", "|u1", [h, w, 3], encoded(colour[::2, ::2].copy(), "JPEG"))),
            bad,
        ),
        "16-bit grey png labelled colour": (
            with_fields(frame, color=image_map("png", "|u1", [h, w, 3], encoded(grey16, "PNG"))),
            bad,
        ),
        "rgba png labelled colour": (
            with_fields(
                frame, color=image_map("png", "|u1", [h, w, 3], encoded(np.dstack([colour, colour[..., :1]]), "PNG"))
            ),
            bad,
        ),
        "jpeg labelled png colour": (
            with_fields(frame, color=image_map("png", "|u1", [h, w, 3], encoded(colour, "JPEG"))),
            bad,
        ),
        "greyscale jpeg colour": (
            with_fields(frame, color=image_map("jpeg", "|u1", [h, w, 3], encoded(colour[..., 0].copy(), "JPEG"))),
            bad,
        ),
        "8-bit png labelled depth": (
            with_fields(frame, depth=image_map("png", "<u2", [h, w], encoded(colour[..., 0].copy(), "PNG"))),
            bad,
        ),
        "truncated png": (
            with_fields(frame, depth=image_map("png", "<u2", [h, w], encoded(frame.depth, "PNG")[:300])),
            bad,
        ),
        "v is true": (with_fields(frame, v=True), {ErrorCode.UNSUPPORTED_VERSION}),
        "v is 1.0": (with_fields(frame, v=1.0), {ErrorCode.UNSUPPORTED_VERSION}),
        "fx = 1e-6": (with_intrinsics(frame, fx=1e-6), bad | {ErrorCode.EMPTY_WORKSPACE}),
        "cy = 1e11": (with_intrinsics(frame, cy=1e11), bad | {ErrorCode.EMPTY_WORKSPACE}),
        "cx = 1e8": (with_intrinsics(frame, cx=1e8), bad | {ErrorCode.EMPTY_WORKSPACE}),
        # a focal length in metres: each axis fits an int32 index, the whole grid not the exact replay's keys
        "fx = fy = 1e-3": (with_intrinsics(frame, fx=1e-3, fy=1e-3), bad),
        "noise of 2^62 elements and no data": (
            with_fields(frame, noise={"dtype": "<f4", "shape": [2**31 - 1, 0, 2**31 - 1], "data": b""}),
            bad,
        ),
        "noise of 3e38": (
            with_fields(
                frame, noise={"dtype": "<f4", "shape": [20, 10], "data": np.full((20, 10), 3e38, np.float32).tobytes()}
            ),
            bad,
        ),
        # a newline in an id would let a client write lines of its own into the server's log
        "robot_id with a forged log line": (
            with_fields(frame, robot_id="r\n2026-12-24 22:00:00,000 WARNING rise_serve.server: FORGED"),
            bad,
        ),
        "request_id with a carriage return": (with_fields(frame, request_id="id\rX"), bad),
        "robot_id with a terminal escape": (with_fields(frame, robot_id="\x1b[2Jr"), bad),
        "want is a string": (with_fields(frame, want="scene"), bad),
        "want names an unknown extra": (with_fields(frame, want=["scene", "weights"]), bad),
        "type is a map": (with_fields(frame, type={"x": 1}), bad),
        "shape of floats": (
            with_fields(frame, depth=image_map("raw", "<u2", [float(h), float(w)], frame.depth.tobytes())),
            bad,
        ),
        "not msgpack": (b"\x93not msgpack", bad),
        "a msgpack list": (msgpack.packb([1, 2, 3]), bad),
        "trailing bytes": (encode_request(InferRequest("t-1", "robot-bad", frame, seed=0)) + b"\0", bad),
    }


def leaks_internals(text: str) -> list[str]:
    """What in an error message looks like a server internal (a library message, a path, a repr)."""
    tells = ("\x1b", "/root", "/usr/", ".py", ".cpp", "Traceback", "<class", "b'", "Error]", "object at")
    found = [t for t in tells if t in text]
    return found + re.findall(r"0x[0-9a-fA-F]{6,}", text)  # addresses
