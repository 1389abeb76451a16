"""openpi observations onto our requests, our replies onto openpi results (table: docs/protocol.md).

openpi's policies take a dict of arrays under policy-defined keys and answer a dict with
`actions` [horizon, action_dim]. For RISE the keys are:

    observation/image        colour, uint8 [H, W, 3] RGB                        required
    observation/depth        depth, uint16 [H, W] registered to the colour      required
    observation/intrinsics   [fx, fy, cx, cy] or the 3x3 camera matrix           required
    observation/depth_scale  metres per depth unit                                0.001
    seed, noise, deadline_ms, robot_id   as in our own request                    optional

Anything else (`prompt`, `observation/state`, ...) is not a RISE input and is ignored, so
observation dicts made for other openpi policies need only the keys above added.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from ...protocol.fields import describe
from ...protocol.frames import RGBD, Intrinsics, as_intrinsics
from ...protocol.wire import PROTOCOL_VERSION, ErrorCode, ErrorReply, InferReply, InferRequest, ProtocolError

IMAGE = "observation/image"
DEPTH = "observation/depth"
INTRINSICS = "observation/intrinsics"
DEPTH_SCALE = "observation/depth_scale"
DEFAULT_DEPTH_SCALE = 0.001


def to_request(observation: Any, request_id: str, default_robot_id: str) -> InferRequest:
    """Our request for one openpi observation; ProtocolError(bad_request) naming the openpi key at fault."""
    if not isinstance(observation, Mapping):
        raise _bad(f"an observation is a dict (msgpack map), got {type(observation).__name__}", request_id)
    color = _array(observation, IMAGE, "the colour image, uint8 [H, W, 3] RGB", request_id)
    depth = _array(observation, DEPTH, "the depth image, uint16 [H, W] registered to the colour image", request_id)
    robot_id = observation.get("robot_id", default_robot_id)
    if not isinstance(robot_id, str):
        raise _bad(f"robot_id must be a string, got {type(robot_id).__name__}", request_id)
    noise = observation.get("noise")
    if noise is not None and not (isinstance(noise, np.ndarray) and noise.dtype == np.float32):
        shown = _shown(noise) if isinstance(noise, np.ndarray) else type(noise).__name__
        raise _bad(f"noise must be a float32 array [horizon, action_dim], got {shown}", request_id)
    try:
        intrinsics = _intrinsics(observation.get(INTRINSICS))
        depth_scale = _number(observation, DEPTH_SCALE, DEFAULT_DEPTH_SCALE)
        seed, deadline_ms = _integer(observation, "seed"), _number(observation, "deadline_ms", None)
    except ValueError as exc:
        raise _bad(str(exc), request_id) from None
    try:
        frame = RGBD(color=color, depth=depth, intrinsics=intrinsics, depth_scale=depth_scale)
    except ValueError as exc:  # RGBD names its fields: say which openpi keys they are
        raise _bad(f"{exc} (color is {IMAGE}, depth is {DEPTH})", request_id) from None
    return InferRequest(request_id, robot_id, frame, seed=seed, noise=noise, deadline_ms=deadline_ms)


def to_result(reply: InferReply) -> dict[str, Any]:
    """The openpi result dict: `actions` first, openpi's timing dicts, and what names the chunk."""
    t = reply.timings
    compute = t.encoder + t.transformer + t.diffusion
    return {
        "actions": reply.chunk.actions,  # float32 [horizon, 10], camera frame, layout below
        "layout": list(reply.chunk.layout),
        "frame": reply.chunk.frame,
        "request_id": reply.chunk.request_id,
        "model_id": reply.chunk.model_id,
        "num_tokens": reply.chunk.num_tokens,
        # openpi's names: the server's time for the request, and the model's share of it
        "server_timing": {
            "infer_ms": (reply.server_send_time - reply.server_receive_time) * 1e3,
            **{f"{stage}_ms": ms for stage, ms in asdict(t).items() if stage != "batch_size"},
            "batch_size": t.batch_size,
        },
        "policy_timing": {"infer_ms": compute},
    }


def error_text(error: ErrorReply) -> str:
    """Our structured error as the text frame that openpi's client raises (RuntimeError) to its caller."""
    return json.dumps(
        {
            "v": PROTOCOL_VERSION,
            "type": "error",
            "code": error.code.value,
            "message": error.message,
            "request_id": error.request_id,
        }
    )


def _bad(message: str, request_id: str | None) -> ProtocolError:
    return ProtocolError(ErrorCode.BAD_REQUEST, message, request_id)


def _array(observation: Mapping[str, Any], key: str, what: str, request_id: str) -> np.ndarray:
    value = observation.get(key)
    if not isinstance(value, np.ndarray):
        found = "missing" if value is None else f"a {type(value).__name__}, not an array"
        raise _bad(f"{key} is {found}: send {what}", request_id)
    return value


def _intrinsics(value: Any) -> Intrinsics:
    """As strict as every other front-end (`as_intrinsics`): a 3x3 matrix must be a pinhole camera's."""
    if isinstance(value, list | tuple | np.ndarray):
        try:
            k = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            k = None
        if k is not None and k.shape in ((3, 3), (4,)):
            try:
                return as_intrinsics(k)
            except ValueError as exc:
                raise ValueError(f"{INTRINSICS}: {exc}") from None
    raise ValueError(f"{INTRINSICS} must be [fx, fy, cx, cy] or the 3x3 camera matrix, got {_shown(value)}")


def _number(observation: Mapping[str, Any], key: str, default: float | None) -> Any:
    value = observation.get(key, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{key} must be a number, got {type(value).__name__}")
    return float(value)


def _integer(observation: Mapping[str, Any], key: str) -> int | None:
    value = observation.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{key} must be an integer, got {type(value).__name__}")
    return int(value)


def _shown(value: Any) -> str:
    """A peer's value for an error message: arrays by dtype and shape, the rest as the wire describes them."""
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {list(value.shape)}"
    return describe(value)
