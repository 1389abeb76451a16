"""Pre-encoded request payloads, so the load generator spends no time encoding images.

Each recorded frame is encoded once by the protocol's own `encode_request` (so the bytes are
exactly what PolicyClient would send) and re-packed with `request_id` and `robot_id` moved to
the end of the msgpack map (decoders look fields up by name; order carries no meaning). A
request is then the constant head plus a few dozen bytes of ids: one concatenation, no
image work, and no change to the wire codec.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import msgpack

from ...protocol.frames import RGBD
from ...protocol.recordings.reader import RecordedFrames
from ...protocol.wire import InferRequest, encode_request

_STAMPED = ("request_id", "robot_id")
_KEYS = {key: msgpack.packb(key) for key in _STAMPED}


class PayloadTemplate:
    """An infer request for one frame whose ids are filled in per send."""

    def __init__(
        self, frame: RGBD, color_encoding: str = "raw", depth_encoding: str = "raw", deadline_ms: float | None = None
    ):
        self.deadline_ms = deadline_ms
        encoded = encode_request(
            InferRequest(request_id="-", robot_id="-", frame=frame, deadline_ms=deadline_ms),
            color_encoding,
            depth_encoding,
        )
        message = msgpack.unpackb(encoded, raw=False)
        fixed = [(key, value) for key, value in message.items() if key not in _STAMPED]
        header = msgpack.Packer().pack_map_header(len(fixed) + len(_STAMPED))
        self._head = header + b"".join(msgpack.packb(key) + msgpack.packb(value) for key, value in fixed)

    def payload(self, request_id: str, robot_id: str) -> bytes:
        return b"".join(
            (self._head, _KEYS["request_id"], msgpack.packb(request_id), _KEYS["robot_id"], msgpack.packb(robot_id))
        )

    def __len__(self) -> int:
        """Bytes of the constant part (images and settings)."""
        return len(self._head)


def load_templates(
    folder: Path,
    color_encoding: str = "raw",
    depth_encoding: str = "raw",
    max_frames: int | None = None,
    deadline_ms: float | None = None,
) -> Sequence[PayloadTemplate]:
    recorded = RecordedFrames(folder)
    indices = recorded.indices[:max_frames] if max_frames else recorded.indices
    return [PayloadTemplate(recorded.frame(i), color_encoding, depth_encoding, deadline_ms) for i in indices]
