"""Unpack a msgpack map without copying its large binary values.

msgpack's own unpacker copies every `bin` value into a new `bytes`: for a raw 1280x720 RGB-D
request that is a second copy of 4.4 MB of pixels, made before the server has even decided
whether to admit the request. Here the top-level map (and the maps inside it, one level down:
the image maps) is walked by header, every small value is decoded by msgpack itself, and each
`bin` value of BIG bytes or more comes back as a read-only memoryview of the received buffer.

The walk reads msgpack headers only (format: github.com/msgpack/msgpack/blob/master/spec.md);
it refuses what msgpack would refuse (truncation, trailing bytes, the unused 0xc1) and, to stay
cheap on hostile input, any message with more than MAX_ITEMS values.
"""

from __future__ import annotations

import struct
from typing import Any

import msgpack

BIG = 64 * 1024  # bin values at least this long are returned as views, smaller ones as bytes
MAX_ITEMS = 10_000  # values walked per message; a request has a few dozen


class TooManyValues(ValueError):
    """A message of more than MAX_ITEMS msgpack values, however well formed."""


_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
          0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17}  # fmt: skip
_SIZED = {
    0xC4: (1, 0),
    0xC5: (2, 0),
    0xC6: (4, 0),
    0xC7: (1, 1),
    0xC8: (2, 1),
    0xC9: (4, 1),
    0xD9: (1, 0),
    0xDA: (2, 0),
    0xDB: (4, 0),
}  # fmt: skip  (length bytes, ext type byte)
_COUNTED = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}  # length bytes, objects per entry
_BIN = (0xC4, 0xC5, 0xC6)
_UINT = {1: ">B", 2: ">H", 4: ">I"}


class _Walk:
    def __init__(self, buffer: memoryview):
        self.buffer, self.items = buffer, 0

    def _length(self, at: int, size: int) -> int:
        if at + size > len(self.buffer):
            raise ValueError("truncated msgpack header")
        return struct.unpack_from(_UINT[size], self.buffer, at)[0]

    def head(self, at: int) -> tuple[int, int, int]:
        """(where the object's payload starts, its payload bytes, how many objects follow inside)."""
        self.items += 1
        if self.items > MAX_ITEMS:
            raise TooManyValues(f"more than {MAX_ITEMS} msgpack values in one message")
        if at >= len(self.buffer):
            raise ValueError("truncated msgpack message")
        byte = self.buffer[at]
        if byte <= 0x7F or byte >= 0xE0:  # positive and negative fixint
            return at + 1, 0, 0
        if byte <= 0x8F:
            return at + 1, 0, 2 * (byte & 0x0F)  # fixmap
        if byte <= 0x9F:
            return at + 1, 0, byte & 0x0F  # fixarray
        if byte <= 0xBF:
            return at + 1, byte & 0x1F, 0  # fixstr
        if byte in _FIXED:
            return at + 1, _FIXED[byte], 0
        if byte in _SIZED:
            size, ext = _SIZED[byte]
            return at + 1 + size + ext, self._length(at + 1, size), 0
        if byte in _COUNTED:
            size, per = _COUNTED[byte]
            return at + 1 + size, 0, per * self._length(at + 1, size)
        raise ValueError(f"byte 0x{byte:02x} starts no msgpack value")

    def end(self, at: int) -> int:
        """Where the object starting at `at` ends."""
        pending = 1
        while pending:
            start, size, inside = self.head(at)
            at = start + size
            if at > len(self.buffer) or inside > len(self.buffer) - at:  # each object takes a byte at least
                raise ValueError("truncated msgpack message")
            pending += inside - 1
        return at

    def value(self, at: int, depth: int) -> tuple[Any, int]:
        """The object at `at` (maps walked `depth` levels deep, big bins as views) and its end."""
        byte = self.buffer[at] if at < len(self.buffer) else -1
        if byte in _BIN:
            start, size, _ = self.head(at)
            end = start + size
            if end > len(self.buffer):
                raise ValueError("truncated msgpack bin")
            view = self.buffer[start:end]
            return (view if size >= BIG else bytes(view)), end
        if depth > 0 and (0x80 <= byte <= 0x8F or byte in (0xDE, 0xDF)):
            start, _, inside = self.head(at)
            entries, at = {}, start
            for _ in range(inside // 2):
                key_end = self.end(at)
                key = msgpack.unpackb(self.buffer[at:key_end], raw=False)
                if not isinstance(key, str):
                    raise ValueError("map keys must be strings")
                entries[key], at = self.value(key_end, depth - 1)
            return entries, at
        end = self.end(at)
        return msgpack.unpackb(self.buffer[at:end], raw=False, strict_map_key=True), end


def unpack(payload: bytes | memoryview, depth: int = 2) -> Any:
    """Like msgpack.unpackb, but maps `depth` levels deep keep big bin values as memoryviews.

    Raises ValueError for anything that is not exactly one msgpack value.
    """
    buffer = memoryview(payload).cast("B") if not isinstance(payload, bytes) else memoryview(payload)
    walk = _Walk(buffer.toreadonly())
    try:
        value, end = walk.value(0, depth)
    except (msgpack.UnpackException, TypeError) as exc:
        raise ValueError(str(exc)) from None
    if end != len(buffer):
        raise ValueError("bytes after the msgpack message")
    return value
