"""The rise-serve wire protocol: one msgpack codec for server and client (docs/protocol.md).

Never pickle. Every message is a msgpack map with the protocol version `v` and a `type`.
Arrays travel as {"dtype", "shape", "data"} maps and decode as zero-copy read-only views.
Decoding validates every field and raises `ProtocolError` with a stable code and a message
that says what to fix.
"""

from __future__ import annotations

import math
import struct
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

import msgpack
import numpy as np

from .frames import RGBD, Intrinsics
from .images import COLOR_ENCODINGS, DEPTH_ENCODINGS, decode_image, encode_image

PROTOCOL_VERSION = 1
CONTENT_TYPE = "application/msgpack"
MAX_IMAGE_SIDE = 8192
MAX_ID_LENGTH = 128
# The access token is transport metadata, not part of a message: HTTP sends it as
# "Authorization: Bearer <token>", Zenoh as the query's attachment. It is checked before
# the body is parsed.
MAX_TOKEN_LENGTH = 4096


class ErrorCode(str, Enum):
    BAD_REQUEST = "bad_request"
    UNAUTHORIZED = "unauthorized"
    PAYLOAD_TOO_LARGE = "payload_too_large"
    EMPTY_WORKSPACE = "empty_workspace"
    OVERLOADED = "overloaded"
    DEADLINE_EXCEEDED = "deadline_exceeded"
    UNSUPPORTED_VERSION = "unsupported_version"
    INTERNAL = "internal"

    @property
    def http_status(self) -> int:
        return _HTTP_STATUS[self]

    @property
    def retryable(self) -> bool:
        """Whether sending the same request again later can succeed."""
        return self in (ErrorCode.OVERLOADED, ErrorCode.DEADLINE_EXCEEDED, ErrorCode.INTERNAL)


_HTTP_STATUS = {
    ErrorCode.BAD_REQUEST: 400,
    ErrorCode.UNAUTHORIZED: 401,
    ErrorCode.PAYLOAD_TOO_LARGE: 413,
    ErrorCode.EMPTY_WORKSPACE: 422,
    ErrorCode.OVERLOADED: 503,
    ErrorCode.DEADLINE_EXCEEDED: 504,
    ErrorCode.UNSUPPORTED_VERSION: 400,
    ErrorCode.INTERNAL: 500,
}


class ProtocolError(Exception):
    """A request or reply that cannot be used, with the code the peer should see."""

    def __init__(self, code: ErrorCode, message: str, request_id: str | None = None):
        super().__init__(message)
        self.code, self.message, self.request_id = code, message, request_id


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


@dataclass(frozen=True)
class ActionChunk:
    """The policy's answer: actions [T, 10] float32 in the camera frame, layout named."""

    request_id: str
    model_id: str
    actions: np.ndarray
    layout: tuple[str, ...]
    frame: str = "camera"
    num_tokens: int = 0


@dataclass(frozen=True)
class InferReply:
    chunk: ActionChunk
    timings: ServerTimings = field(default_factory=ServerTimings)
    server_receive_time: float = 0.0  # server wall clock (unix seconds), for logs only
    server_send_time: float = 0.0


@dataclass(frozen=True)
class ErrorReply:
    code: ErrorCode
    message: str
    request_id: str | None = None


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


# ---------------------------------------------------------------- arrays


def pack_array(array: np.ndarray) -> dict[str, Any]:
    array = np.ascontiguousarray(array)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"arrays of dtype {array.dtype} are not sent over the wire")
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def unpack_array(value: Any, name: str) -> np.ndarray:
    if not isinstance(value, dict) or not {"dtype", "shape", "data"} <= set(value):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{name} must be an array map with dtype, shape and data")
    try:
        dtype = np.dtype(value["dtype"])
        shape = tuple(int(d) for d in value["shape"])
    except (TypeError, ValueError) as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{name}: bad dtype or shape ({exc})") from None
    if dtype.kind not in "biuf" or any(d < 0 for d in shape) or not isinstance(value["data"], bytes):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{name}: only numeric arrays with non-negative shapes are accepted")
    if len(value["data"]) != math.prod(shape) * dtype.itemsize:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{name}: {len(value['data'])} bytes do not make {shape} {dtype}")
    return np.frombuffer(value["data"], dtype=dtype).reshape(shape)


# ---------------------------------------------------------------- requests


def encode_request(request: InferRequest, color_encoding: str = "raw", depth_encoding: str = "raw") -> bytes:
    return _pack_with_views(request_message(request, color_encoding, depth_encoding))


def request_message(request: InferRequest, color_encoding: str = "raw", depth_encoding: str = "raw") -> dict[str, Any]:
    """The request as a msgpack-ready map; raw image data are views of the frame's arrays."""
    frame = request.frame
    if color_encoding not in COLOR_ENCODINGS or depth_encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"colour encodings: {COLOR_ENCODINGS}; depth encodings: {DEPTH_ENCODINGS}")
    return {
        "v": PROTOCOL_VERSION,
        "type": "infer",
        "request_id": request.request_id,
        "robot_id": request.robot_id,
        "color": _image_field(frame.color, color_encoding),
        "depth": _image_field(frame.depth, depth_encoding),
        "depth_scale": float(frame.depth_scale),
        "intrinsics": list(frame.intrinsics.as_tuple()),
        "capture_time": float(frame.capture_time),
        "seed": request.seed,
        "noise": None if request.noise is None else pack_array(np.asarray(request.noise, dtype=np.float32)),
        "deadline_ms": request.deadline_ms,
    }


def _image_field(array: np.ndarray, encoding: str) -> dict[str, Any]:
    # raw images travel as views of the arrays: their bytes are copied once, into the message
    data = np.ascontiguousarray(array).data.cast("B") if encoding == "raw" else encode_image(array, encoding)
    return {"encoding": encoding, "dtype": array.dtype.str, "shape": list(array.shape), "data": data}


def _pack_with_views(message: dict[str, Any]) -> bytes:
    """Exactly msgpack.packb(message, use_bin_type=True), with one copy of the image bytes instead of three.

    Copying each image to bytes and packing those made fresh multi-MiB buffers per request
    and page-faulted them in (~2700 faults, 13-26 ms here), all under the GIL: the robot's
    control loop waited for it. Here only the small fields go through msgpack; the image
    bytes are joined in once, into memory the allocator reuses from the previous request.
    """
    packer = msgpack.Packer(use_bin_type=True)
    parts: list[bytes | memoryview] = []

    def pack(value: Any) -> None:
        if isinstance(value, dict):
            parts.append(packer.pack_map_header(len(value)))
            for key, item in value.items():
                parts.append(packer.pack(key))
                pack(item)
        elif isinstance(value, bytes | memoryview) and len(value) >= 1 << 16:
            parts.append(_bin_header(len(value)))
            parts.append(value)
        else:
            parts.append(packer.pack(value))

    pack(message)
    return b"".join(parts)


def _bin_header(size: int) -> bytes:
    return b"\xc6" + struct.pack(">I", size)  # msgpack bin 32: only values of 64 KiB and more come here


def _unpack_map(payload: bytes) -> dict[str, Any]:
    try:
        message = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"body is not a msgpack message ({exc})") from None
    if not isinstance(message, dict):
        raise ProtocolError(ErrorCode.BAD_REQUEST, "body must be a msgpack map")
    version = message.get("v")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION,
            f"protocol version {version!r} is not supported; this server speaks version {PROTOCOL_VERSION}",
            _short_str(message.get("request_id")),
        )
    return message


def _short_str(value: Any) -> str | None:
    return value if isinstance(value, str) and len(value) <= MAX_ID_LENGTH else None


def _require_str(message: dict[str, Any], key: str, limit: int = MAX_ID_LENGTH) -> str:
    value = message.get(key)
    if not isinstance(value, str) or not value or len(value) > limit:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{key} must be a non-empty string of at most {limit} characters")
    return value


def _finite_number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{name} must be a finite number, got {value!r}")
    return float(value)


def _finite(message: dict[str, Any], key: str, optional: bool = False) -> float | None:
    value = message.get(key)
    return None if value is None and optional else _finite_number(value, key)


def _decode_image(message: dict[str, Any], key: str, encodings: tuple[str, ...], dtype: str, ndim: int) -> np.ndarray:
    value = message.get(key)
    if not isinstance(value, dict):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{key} must be an image map (encoding, dtype, shape, data)")
    encoding = value.get("encoding")
    shape: Any = value.get("shape")  # checked below before it is used
    if encoding not in encodings:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{key}.encoding must be one of {encodings}, got {encoding!r}")
    if value.get("dtype") != np.dtype(dtype).str:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{key} must be {np.dtype(dtype).name}, got {value.get('dtype')!r}")
    valid_shape = (
        isinstance(shape, list)
        and len(shape) == ndim
        and all(isinstance(d, int) and not isinstance(d, bool) for d in shape)
    )
    if not valid_shape or not all(1 <= d <= MAX_IMAGE_SIDE for d in shape[:2]) or (ndim == 3 and shape[2] != 3):
        expected = "[H, W, 3]" if ndim == 3 else "[H, W]"
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{key}.shape must be {expected} with sides up to {MAX_IMAGE_SIDE}")
    if not isinstance(value.get("data"), bytes):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{key}.data must be binary")
    try:
        return decode_image(value["data"], encoding, np.dtype(dtype), tuple(shape))
    except (ValueError, OSError) as exc:  # PIL raises OSError for undecodable data
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"{key}: cannot decode {encoding} image ({exc})") from None


def decode_request(payload: bytes) -> InferRequest:
    message = _unpack_map(payload)
    request_id = _short_str(message.get("request_id"))
    try:
        if message.get("type") != "infer":
            raise ProtocolError(ErrorCode.BAD_REQUEST, f"expected an 'infer' message, got type {message.get('type')!r}")
        request_id = _require_str(message, "request_id")
        robot_id = _require_str(message, "robot_id")
        intrinsics = message.get("intrinsics")
        if not isinstance(intrinsics, list) or len(intrinsics) != 4:
            raise ProtocolError(ErrorCode.BAD_REQUEST, "intrinsics must be [fx, fy, cx, cy]")
        names = ("fx", "fy", "cx", "cy")
        values = {name: _finite_number(v, f"intrinsics.{name}") for name, v in zip(names, intrinsics, strict=True)}
        color = _decode_image(message, "color", COLOR_ENCODINGS, "uint8", 3)
        depth = _decode_image(message, "depth", DEPTH_ENCODINGS, "<u2", 2)
        depth_scale = _finite_number(message.get("depth_scale"), "depth_scale")
        if not 0 < depth_scale <= 1:
            raise ProtocolError(
                ErrorCode.BAD_REQUEST, f"depth_scale is metres per depth unit, in (0, 1]; got {depth_scale}"
            )
        try:
            frame = RGBD(
                color=color,
                depth=depth,
                intrinsics=Intrinsics(**values),
                depth_scale=depth_scale,
                capture_time=_finite_number(message.get("capture_time"), "capture_time"),
            )
        except ValueError as exc:
            raise ProtocolError(ErrorCode.BAD_REQUEST, str(exc)) from None
        seed = message.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63):
            raise ProtocolError(ErrorCode.BAD_REQUEST, "seed must be an integer in [0, 2^63)")
        noise = message.get("noise")
        if noise is not None:
            noise = unpack_array(noise, "noise")
            if noise.dtype != np.float32 or noise.ndim != 2 or not np.isfinite(noise).all():
                raise ProtocolError(ErrorCode.BAD_REQUEST, "noise must be finite float32 [T, A]")
        deadline = _finite(message, "deadline_ms", optional=True)
        if deadline is not None and deadline <= 0:
            raise ProtocolError(ErrorCode.BAD_REQUEST, "deadline_ms must be positive")
        return InferRequest(
            request_id=request_id, robot_id=robot_id, frame=frame, seed=seed, noise=noise, deadline_ms=deadline
        )
    except ProtocolError as err:
        err.request_id = err.request_id or request_id
        raise


# ---------------------------------------------------------------- replies


def chunk_fields(chunk: ActionChunk) -> dict[str, Any]:
    """The chunk part of a reply, ready to pack (split out so a server can time it)."""
    return {
        "v": PROTOCOL_VERSION,
        "type": "chunk",
        "request_id": chunk.request_id,
        "model_id": chunk.model_id,
        "frame": chunk.frame,
        "layout": list(chunk.layout),
        "actions": pack_array(np.asarray(chunk.actions, dtype=np.float32)),
        "num_tokens": chunk.num_tokens,
    }


def encode_reply(reply: InferReply, fields: dict[str, Any] | None = None) -> bytes:
    """Pack a reply; `fields` may carry `chunk_fields(reply.chunk)` computed earlier."""
    message = dict(fields if fields is not None else chunk_fields(reply.chunk))
    message["timings"] = asdict(reply.timings)
    message["server_receive_time"] = reply.server_receive_time
    message["server_send_time"] = reply.server_send_time
    return msgpack.packb(message, use_bin_type=True)


def encode_error(error: ErrorReply) -> bytes:
    return msgpack.packb(
        {
            "v": PROTOCOL_VERSION,
            "type": "error",
            "request_id": error.request_id,
            "code": error.code.value,
            "message": error.message,
        },
        use_bin_type=True,
    )


def decode_reply(payload: bytes) -> InferReply | ErrorReply:
    """A server's answer to an infer request: a chunk or a structured error."""
    message = _unpack_map(payload)
    kind = message.get("type")
    if kind == "error":
        try:
            code = ErrorCode(message.get("code"))
        except ValueError:
            code = ErrorCode.INTERNAL
        return ErrorReply(code=code, message=str(message.get("message", "")), request_id=message.get("request_id"))
    if kind != "chunk":
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"expected a 'chunk' or 'error' reply, got {kind!r}")
    try:
        actions = unpack_array(message["actions"], "actions")
        timings = ServerTimings(**message.get("timings", {}))
        chunk = ActionChunk(
            request_id=message["request_id"],
            model_id=message["model_id"],
            actions=actions,
            layout=tuple(message["layout"]),
            frame=message["frame"],
            num_tokens=int(message.get("num_tokens", 0)),
        )
    except (KeyError, TypeError) as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"malformed chunk reply ({exc})") from None
    if actions.ndim != 2 or actions.shape[1] != len(chunk.layout) or not np.isfinite(actions).all():
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"chunk actions must be finite [T, {len(chunk.layout)}]")
    return InferReply(
        chunk=chunk,
        timings=timings,
        server_receive_time=float(message.get("server_receive_time", 0)),
        server_send_time=float(message.get("server_send_time", 0)),
    )


def encode_metadata(metadata: ModelMetadata) -> bytes:
    body = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(metadata).items()}
    return msgpack.packb({"v": PROTOCOL_VERSION, "type": "metadata", **body}, use_bin_type=True)


def decode_metadata(payload: bytes) -> ModelMetadata:
    message = _unpack_map(payload)
    if message.get("type") == "error":
        raise ProtocolError(ErrorCode(message.get("code", "internal")), str(message.get("message", "")))
    if message.get("type") != "metadata":
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"expected a 'metadata' message, got {message.get('type')!r}")
    fields_ = {k: v for k, v in message.items() if k not in ("v", "type")}
    try:
        fields_["action_layout"] = tuple(fields_["action_layout"])
        return ModelMetadata(**fields_)
    except (KeyError, TypeError) as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"malformed metadata ({exc})") from None
