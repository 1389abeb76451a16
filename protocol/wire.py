"""The rise-serve wire protocol: one msgpack codec for server and client (docs/protocol.md).

Never pickle. Every message is a msgpack map with the protocol version `v` and a `type`.
Arrays travel as {"dtype", "shape", "data"} maps and decode as zero-copy read-only views.
Decoding validates every field and raises `ProtocolError` with a stable code and a message
that says what to fix (and never echoes a Python repr of what was sent: see `fields.describe`).

A request decodes in two steps: `parse_request` checks every field and the images' declared
type and shape without decoding a pixel (cheap: a server decides on admission with it), and
`RequestEnvelope.decode` then decodes the images.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from dataclasses import fields as dataclass_fields
from typing import Any

import msgpack
import numpy as np

from . import msgpack_views
from .arrays import pack_array as pack_array  # the wire's array maps, re-exported
from .arrays import unpack_array as unpack_array
from .diagnostics import Diagnostics
from .errors import ErrorCode as ErrorCode  # the wire's errors and values, re-exported: one import for codec users
from .errors import ProtocolError as ProtocolError
from .fields import MAX_ID_LENGTH as MAX_ID_LENGTH  # the wire's limits, re-exported
from .fields import (
    MAX_IMAGE_SIDE,
    FieldError,
    describe,
    finite_number,
    is_int,
    optional_finite,
    require_str,
    short_str,
)
from .frames import RGBD, Intrinsics
from .images import COLOR_ENCODINGS, DEPTH_ENCODINGS, ImageDecodeError, check_header, decode_image, encode_image
from .messages import PROTOCOL_VERSION as PROTOCOL_VERSION
from .messages import ActionChunk as ActionChunk
from .messages import ErrorReply as ErrorReply
from .messages import InferReply as InferReply
from .messages import InferRequest as InferRequest
from .messages import ModelMetadata as ModelMetadata
from .messages import ServerTimings as ServerTimings
from .request_body import RequestBody, pack_message
from .scene import WANTS, Scene

CONTENT_TYPE = "application/msgpack"
# HTTP headers that repeat an infer request's fields ahead of its body (transport.RequestHints):
# with the deadline known from the headers, an overloaded server refuses before reading the body.
REQUEST_ID_HEADER = "rise-request-id"
ROBOT_ID_HEADER = "rise-robot-id"
DEADLINE_HEADER = "rise-deadline-ms"  # the body's deadline_ms, or NO_DEADLINE
NO_DEADLINE = "none"  # the body has no deadline_ms: the server's --max-wait-ms is the budget
MAX_NOISE = 100.0  # |initial noise|: N(0, 1) draws never come near; 3e38 would overflow the sampler
# The access token is transport metadata, not part of a message: HTTP sends it as
# "Authorization: Bearer <token>", Zenoh as the query's attachment. It is checked before
# the body is parsed.
MAX_TOKEN_LENGTH = 4096
MAX_WANTS = 8  # entries of a request's `want` list


# ---------------------------------------------------------------- requests


def encode_request(request: InferRequest, color_encoding: str = "raw", depth_encoding: str = "raw") -> bytes:
    return encode_request_body(request, color_encoding, depth_encoding).join()


def encode_request_body(request: InferRequest, color_encoding: str = "raw", depth_encoding: str = "raw") -> RequestBody:
    """The request as parts whose raw images are views of the frame's arrays (a transport sends or joins them)."""
    return pack_message(request_message(request, color_encoding, depth_encoding))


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
        **({"want": list(request.want)} if request.want else {}),  # absent: the request of before
    }


def _image_field(array: np.ndarray, encoding: str) -> dict[str, Any]:
    # raw images travel as views of the arrays: their bytes are copied once, into the message
    data = np.ascontiguousarray(array).data.cast("B") if encoding == "raw" else encode_image(array, encoding)
    return {"encoding": encoding, "dtype": array.dtype.str, "shape": list(array.shape), "data": data}


def _unpack_map(payload: bytes | memoryview, views: bool = False) -> dict[str, Any]:
    """The message as a map; views: big binary values (pixels) as memoryviews of `payload`, not copies."""
    try:
        message = msgpack_views.unpack(payload) if views else msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, _unpack_failure(exc)) from None
    if not isinstance(message, dict):
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"the body must be a msgpack map, got {describe(message)}")
    version = message.get("v")
    if not (is_int(version) and version == PROTOCOL_VERSION):  # strict: true and 1.0 are not versions
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION,
            f"protocol version (field v) must be the integer {PROTOCOL_VERSION}, got {describe(version)}",
            short_str(message.get("request_id")),
        )
    return message


def _unpack_failure(exc: Exception) -> str:
    """What to tell the sender of a body msgpack refused: msgpack's own wording (offsets, internal
    names) does not help them."""
    if "map key" in str(exc):  # a complete message whose maps have other keys than strings
        return "every msgpack map key must be a string"
    if isinstance(exc, UnicodeDecodeError):
        return "every msgpack string must be UTF-8 (send other bytes as msgpack bin)"
    if isinstance(exc, msgpack_views.TooManyValues):
        return f"{exc}: a request has a few dozen (unknown fields count too)"
    return "the body is not one complete msgpack message"


@dataclass(frozen=True)
class EncodedImage:
    """An image map as received: encoding, dtype and shape checked, pixels not yet decoded."""

    encoding: str
    dtype: np.dtype
    shape: tuple[int, ...]
    data: bytes | memoryview

    @property
    def pixels(self) -> int:
        return self.shape[0] * self.shape[1]

    def decode(self, name: str) -> np.ndarray:
        try:
            return decode_image(self.data, self.encoding, self.dtype, self.shape)
        except ImageDecodeError as exc:
            raise ProtocolError(ErrorCode.BAD_REQUEST, f"{name}: {exc}") from None


def _encoded_image(message: dict[str, Any], key: str, encodings: tuple[str, ...], dtype: str) -> EncodedImage:
    value = message.get(key)
    if not isinstance(value, dict):
        raise FieldError(f"{key} must be an image map (encoding, dtype, shape, data), got {describe(value)}")
    encoding, declared, data = value.get("encoding"), value.get("dtype"), value.get("data")
    shape: Any = value.get("shape")  # checked below before it is used
    if encoding not in encodings:
        raise FieldError(f"{key}.encoding must be one of {', '.join(encodings)}, got {describe(encoding)}")
    want = np.dtype(dtype)
    if declared != want.str:
        raise FieldError(f'{key}.dtype must be "{want.str}" ({want.name}), got {describe(declared)}')
    ndim = 3 if key == "color" else 2
    valid = isinstance(shape, list) and len(shape) == ndim and all(is_int(d) for d in shape)
    if not valid or not all(1 <= d <= MAX_IMAGE_SIDE for d in shape[:2]) or (ndim == 3 and shape[2] != 3):
        expected = "[H, W, 3]" if ndim == 3 else "[H, W]"
        raise FieldError(f"{key}.shape must be {expected} with sides from 1 to {MAX_IMAGE_SIDE}")
    if not isinstance(data, bytes | memoryview):
        raise FieldError(f"{key}.data must be binary, got {describe(data)}")
    try:  # the image's own header, before anything is admitted or decoded
        check_header(data, encoding, want, tuple(shape))
    except ImageDecodeError as exc:
        raise FieldError(f"{key}: {exc}") from None
    return EncodedImage(encoding=encoding, dtype=want, shape=tuple(shape), data=data)


@dataclass(frozen=True)
class RequestEnvelope:
    """An infer request whose every field is checked, with its images still encoded.

    Parsing costs no image decoding, so a server can admit or refuse the request first and
    decode only what it admitted (`decode`).
    """

    request_id: str
    robot_id: str
    color: EncodedImage
    depth: EncodedImage
    intrinsics: Intrinsics
    depth_scale: float
    capture_time: float
    seed: int | None = None
    noise: np.ndarray | None = None
    deadline_ms: float | None = None
    want: tuple[str, ...] = ()

    @property
    def height(self) -> int:
        return self.depth.shape[0]

    @property
    def width(self) -> int:
        return self.depth.shape[1]

    def decode(self) -> InferRequest:
        """The request with its images decoded; ProtocolError(bad_request) if an image is not what it claims."""
        try:
            frame = RGBD(
                color=self.color.decode("color"),
                depth=self.depth.decode("depth"),
                intrinsics=self.intrinsics,
                depth_scale=self.depth_scale,
                capture_time=self.capture_time,
            )
        except ProtocolError as err:
            err.request_id = self.request_id
            raise
        except ValueError as exc:  # RGBD's own checks, already ensured by parsing; kept as a backstop
            raise ProtocolError(ErrorCode.BAD_REQUEST, str(exc), self.request_id) from None
        return InferRequest(
            request_id=self.request_id,
            robot_id=self.robot_id,
            frame=frame,
            seed=self.seed,
            noise=self.noise,
            deadline_ms=self.deadline_ms,
            want=self.want,
        )


def parse_request(payload: bytes | memoryview) -> RequestEnvelope:
    """Check an infer request without decoding its images (see `RequestEnvelope`).

    Raw image data stays in `payload` (memoryviews), so parsing copies no pixel.
    """
    message = _unpack_map(payload, views=True)
    request_id = short_str(message.get("request_id"))
    try:
        return _envelope(message)
    except FieldError as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, str(exc), request_id) from None
    except ProtocolError as err:
        err.request_id = err.request_id or request_id
        raise


def _envelope(message: dict[str, Any]) -> RequestEnvelope:
    if message.get("type") != "infer":
        raise FieldError(f"expected an 'infer' message, got type {describe(message.get('type'))}")
    request_id = require_str(message, "request_id")
    robot_id = require_str(message, "robot_id")
    intrinsics = message.get("intrinsics")
    if not isinstance(intrinsics, list) or len(intrinsics) != 4:
        raise FieldError(f"intrinsics must be [fx, fy, cx, cy], got {describe(intrinsics)}")
    names = ("fx", "fy", "cx", "cy")
    values = {name: finite_number(v, f"intrinsics.{name}") for name, v in zip(names, intrinsics, strict=True)}
    if values["fx"] <= 0 or values["fy"] <= 0:
        raise FieldError(f"focal lengths must be positive, got fx={values['fx']:g}, fy={values['fy']:g}")
    color = _encoded_image(message, "color", COLOR_ENCODINGS, "uint8")
    depth = _encoded_image(message, "depth", DEPTH_ENCODINGS, "<u2")
    if depth.shape != color.shape[:2]:
        raise FieldError(
            f"depth {list(depth.shape)} and color {list(color.shape[:2])} sizes differ: align depth to colour"
        )
    depth_scale = finite_number(message.get("depth_scale"), "depth_scale")
    if not 0 < depth_scale <= 1:
        raise FieldError(f"depth_scale is metres per depth unit, in (0, 1]; got {depth_scale:g}")
    seed = message.get("seed")
    if seed is not None and not (is_int(seed) and 0 <= seed < 2**63):
        raise FieldError(f"seed must be an integer in [0, 2^63), got {describe(seed)}")
    noise = message.get("noise")
    if noise is not None:
        noise = unpack_array(noise, "noise")
        if noise.dtype != np.float32 or noise.ndim != 2 or not np.isfinite(noise).all():
            raise FieldError("noise must be finite float32 [T, A]")
        if np.abs(noise).max(initial=0.0) > MAX_NOISE:
            raise FieldError(f"noise holds standard normal draws; values beyond +-{MAX_NOISE:g} are refused")
    deadline = optional_finite(message, "deadline_ms")
    if deadline is not None and deadline <= 0:
        raise FieldError(f"deadline_ms must be positive, got {deadline:g}")
    return RequestEnvelope(
        request_id=request_id,
        robot_id=robot_id,
        color=color,
        depth=depth,
        intrinsics=Intrinsics(**values),
        depth_scale=depth_scale,
        capture_time=finite_number(message.get("capture_time"), "capture_time"),
        seed=seed,
        noise=noise,
        deadline_ms=deadline,
        want=_wants(message.get("want")),
    )


def _wants(value: Any) -> tuple[str, ...]:
    """The `want` list: nil or absent asks for nothing extra; anything else must be known names."""
    if value is None:
        return ()
    names = ", ".join(f'"{w}"' for w in WANTS)
    if not isinstance(value, list) or len(value) > MAX_WANTS or not all(isinstance(w, str) for w in value):
        raise FieldError(f"want must be a list of at most {MAX_WANTS} names from {names}, got {describe(value)}")
    unknown = [w for w in value if w not in WANTS]
    if unknown:
        raise FieldError(f"want: this server can return {names}, not {describe(unknown[0])}")
    return tuple(dict.fromkeys(value))  # each once, in the order asked


def decode_request(payload: bytes | memoryview) -> InferRequest:
    """Parse and decode in one step (what a peer without admission control needs)."""
    return parse_request(payload).decode()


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


_TIMING_FIELDS = tuple(f.name for f in dataclass_fields(ServerTimings))


def encode_reply(reply: InferReply, fields: dict[str, Any] | None = None) -> bytes:
    """Pack a reply; `fields` may carry `chunk_fields(reply.chunk)` computed earlier."""
    message = dict(fields if fields is not None else chunk_fields(reply.chunk))
    message["timings"] = {name: getattr(reply.timings, name) for name in _TIMING_FIELDS}  # asdict: 10x slower
    message["server_receive_time"] = reply.server_receive_time
    message["server_send_time"] = reply.server_send_time
    if reply.diagnostics is not None:
        message["diagnostics"] = reply.diagnostics.to_message()
    if reply.scene is not None:
        message["scene"] = reply.scene.to_message()
    return msgpack.packb(message, use_bin_type=True)


def encode_error(error: ErrorReply) -> bytes:
    message: dict[str, Any] = {
        "v": PROTOCOL_VERSION,
        "type": "error",
        "request_id": error.request_id,
        "code": error.code.value,
        "message": error.message,
    }
    if error.retry_after_ms is not None:  # additive to version 1: older clients ignore it
        message["retry_after_ms"] = int(error.retry_after_ms)
    if error.diagnostics is not None:
        message["diagnostics"] = error.diagnostics.to_message()
    return msgpack.packb(message, use_bin_type=True)


def _diagnostics(message: dict[str, Any]) -> Diagnostics | None:
    value = message.get("diagnostics")
    if value is None:
        return None
    try:
        return Diagnostics.from_message(value)
    except ValueError as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"malformed reply diagnostics ({exc})") from None


def _error_code(value: object) -> ErrorCode:
    """A peer's error code; one this version does not know (a newer server's) reads as internal."""
    try:
        return ErrorCode(value)
    except ValueError:
        return ErrorCode.INTERNAL


def decode_reply(payload: bytes | memoryview) -> InferReply | ErrorReply:
    """A server's answer to an infer request: a chunk or a structured error."""
    message = _unpack_map(payload)
    kind = message.get("type")
    if kind == "error":
        code = _error_code(message.get("code"))
        retry = message.get("retry_after_ms")
        return ErrorReply(
            code=code,
            message=str(message.get("message", "")),
            request_id=short_str(message.get("request_id")),
            retry_after_ms=retry if isinstance(retry, int) and is_int(retry) and retry >= 0 else None,
            diagnostics=_diagnostics(message),
        )
    if kind != "chunk":
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"expected a 'chunk' or 'error' reply, got type {describe(kind)}")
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
        scene = None if message.get("scene") is None else Scene.from_message(message["scene"])
        received, sent = float(message.get("server_receive_time", 0)), float(message.get("server_send_time", 0))
    except (KeyError, TypeError, ValueError, FieldError) as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"malformed chunk reply ({exc})") from None
    if actions.ndim != 2 or actions.shape[1] != len(chunk.layout) or not np.isfinite(actions).all():
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"chunk actions must be finite [T, {len(chunk.layout)}]")
    return InferReply(
        chunk=chunk,
        timings=timings,
        server_receive_time=received,
        server_send_time=sent,
        diagnostics=_diagnostics(message),
        scene=scene,
    )


def encode_metadata(metadata: ModelMetadata) -> bytes:
    body = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(metadata).items()}
    return msgpack.packb({"v": PROTOCOL_VERSION, "type": "metadata", **body}, use_bin_type=True)


def decode_metadata(payload: bytes) -> ModelMetadata:
    message = _unpack_map(payload)
    if message.get("type") == "error":
        raise ProtocolError(_error_code(message.get("code")), str(message.get("message", "")))
    if message.get("type") != "metadata":
        raise ProtocolError(
            ErrorCode.BAD_REQUEST, f"expected a 'metadata' message, got type {describe(message.get('type'))}"
        )
    known = {f.name for f in dataclass_fields(ModelMetadata)}
    fields_ = {k: v for k, v in message.items() if k in known}  # a newer server's fields are ignored
    try:
        fields_["action_layout"] = tuple(fields_["action_layout"])
        return ModelMetadata(**fields_)
    except (KeyError, TypeError) as exc:
        raise ProtocolError(ErrorCode.BAD_REQUEST, f"malformed metadata ({exc})") from None
