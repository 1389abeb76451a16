"""The values the wire carries, as frozen dataclasses: a request, its reply or error, the model's metadata.

`wire` encodes and decodes them; nothing here knows msgpack.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .diagnostics import Diagnostics
from .errors import ErrorCode
from .frames import RGBD
from .scene import Scene

PROTOCOL_VERSION = 1


@dataclass(frozen=True)
class InferRequest:
    """One frame from one robot. `deadline_ms` is a budget from the server's receipt (no
    cross-machine clock comparison); a request still queued past it is answered, not computed."""

    request_id: str
    robot_id: str
    frame: RGBD
    seed: int | None = None
    noise: np.ndarray | None = None  # float32 [T, A]
    deadline_ms: float | None = None
    want: tuple[str, ...] = ()  # extras the reply should carry, from `scene.WANTS` (e.g. "scene")


@dataclass(frozen=True)
class ServerTimings:
    """Milliseconds per server stage, kept apart from the actions."""

    queue_wait: float = 0.0
    decode: float = 0.0
    preprocess: float = 0.0
    encoder: float = 0.0
    transformer: float = 0.0
    diffusion: float = 0.0
    encode: float = 0.0
    batch_size: int = 1

    @property
    def compute_ms(self) -> float:
        """How long the server worked on the request: every stage but the queue wait."""
        return self.decode + self.preprocess + self.encoder + self.transformer + self.diffusion + self.encode


# The columns of a RISE action row, camera frame: xyz metres, rot6d (the rotation matrix's first two
# rows), gripper width metres (docs/protocol.md). Server and client read them from here.
ACTION_LAYOUT = ("x", "y", "z", "r00", "r01", "r02", "r10", "r11", "r12", "width")
ACTION_FRAME = "camera"


@dataclass(frozen=True)
class ActionChunk:
    """The policy's answer: actions [T, 10] float32 in the camera frame, layout named."""

    request_id: str
    model_id: str
    actions: np.ndarray
    layout: tuple[str, ...]
    frame: str = ACTION_FRAME
    num_tokens: int = 0


@dataclass(frozen=True)
class InferReply:
    chunk: ActionChunk
    timings: ServerTimings = field(default_factory=ServerTimings)
    server_receive_time: float = 0.0  # server wall clock (unix seconds), for logs only
    server_send_time: float = 0.0
    diagnostics: Diagnostics | None = None  # telemetry about the input frame, beside timings
    scene: Scene | None = None  # only when the request asked for it (want: ["scene"])


@dataclass(frozen=True)
class ErrorReply:
    code: ErrorCode
    message: str
    request_id: str | None = None
    retry_after_ms: int | None = None  # overloaded / deadline_exceeded: when a retry may be admitted
    diagnostics: Diagnostics | None = None


@dataclass(frozen=True)
class ModelMetadata:
    """What a client needs to know about the served model."""

    model_id: str
    model_name: str
    untrained: bool
    horizon: int
    action_dim: int
    action_layout: tuple[str, ...]
    action_frame: str
    config: dict[str, Any]
    processing: dict[str, Any]
    diffusion: dict[str, Any]
    inputs: dict[str, Any]
    protocol_version: int = PROTOCOL_VERSION
    training: dict[str, Any] = field(default_factory=dict)  # what the model was trained on (rise-config.json)
