"""An encoded message as parts: its small msgpack fields packed, its images still views of the frame.

`RequestBody.join()` is the message's bytes, exactly `msgpack.packb(message, use_bin_type=True)`.
A transport that writes to a socket can send `chunks()` instead, so the server is already
reading the first part of a 4.4 MB frame while the robot copies the rest
(`HttpTransport`; docs/benchmarks.md).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import msgpack

VIEW_BYTES = 1 << 16  # binary values this large stay views of the caller's memory until sent
CHUNK_BYTES = 1 << 18  # what chunks() copies at a time: 256 KiB (64 KiB lost most of the gain)


@dataclass(frozen=True)
class RequestBody:
    parts: tuple[bytes | memoryview, ...]

    @property
    def size(self) -> int:
        return sum(len(part) for part in self.parts)

    def join(self) -> bytes:
        """The whole message, one copy of the image bytes."""
        return b"".join(self.parts)

    def chunks(self, chunk_bytes: int = CHUNK_BYTES) -> Iterator[bytes]:
        """The message as `bytes` of at most ~`chunk_bytes`, copied one at a time as they are asked for."""
        small: list[bytes | memoryview] = []
        for part in self.parts:
            if isinstance(part, memoryview):
                if small:
                    yield b"".join(small)
                    small = []
                for start in range(0, len(part), chunk_bytes):
                    yield bytes(part[start : start + chunk_bytes])
            else:
                small.append(part)
        if small:
            yield b"".join(small)


def as_bytes(message: bytes | RequestBody) -> bytes:
    """The message's bytes: `message` itself, or a body's parts joined."""
    return message if isinstance(message, bytes) else message.join()


def pack_message(message: dict[str, Any]) -> RequestBody:
    """`message` packed as msgpack.packb(message, use_bin_type=True) would, with no copy of its images.

    Copying each image to bytes and packing those made fresh multi-MiB buffers per request and
    page-faulted them in (~2700 faults, 13-26 ms here), all under the GIL: the robot's control
    loop waited for it. Here only the small fields go through msgpack; binary values of 64 KiB
    and more stay views until the message is joined or sent.
    """
    parts: list[bytes | memoryview] = []
    _pack_into(message, msgpack.Packer(use_bin_type=True), parts)
    return RequestBody(tuple(parts))


def _pack_into(value: Any, packer: msgpack.Packer, parts: list[bytes | memoryview]) -> None:
    # a module function, not a recursive closure: that closure and its cell form a cycle which
    # kept `parts`, and with it views of the frame, alive until the next garbage collection
    if isinstance(value, dict):
        parts.append(packer.pack_map_header(len(value)))
        for key, item in value.items():
            parts.append(packer.pack(key))
            _pack_into(item, packer, parts)
    elif isinstance(value, bytes | memoryview) and len(value) >= VIEW_BYTES:
        parts.append(_bin32_header(len(value)))
        parts.append(memoryview(value))
    else:
        parts.append(packer.pack(value))


def _bin32_header(size: int) -> bytes:
    return b"\xc6" + struct.pack(">I", size)  # msgpack bin 32: only values of 64 KiB and more come here
