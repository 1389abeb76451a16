"""rise-view --server: send one recorded frame to a live rise-serve and draw what that server computed.

The request asks for the scene (`want: ["scene"]`, docs/protocol.md): the reply then carries
the cropped, voxelised points the server's encoder got and its token cells beside the actions
and diagnostics. Only the faint full cloud is computed here, from the frame itself. The kernel's
byte transports and codec do the talking (the robot client is not needed).
"""

from __future__ import annotations

import sys
import time
import uuid
from typing import TYPE_CHECKING

import numpy as np

from ..model.config import ProcessingConfig
from ..model.diagnostics import add_model_counts, measure_input
from ..protocol.frames import RGBD
from ..protocol.scene import SCENE, Scene
from ..protocol.transport import TransportError
from ..protocol.transport.connect import ConnectError, Server, Target, connect
from ..protocol.wire import ErrorCode, ErrorReply, InferReply, InferRequest, ProtocolError, decode_reply, encode_request
from .view_scene import ViewScene, scene_view

if TYPE_CHECKING:
    from .view_cli import ViewConfig

__all__ = ["RemoteError", "served_scene"]

ROBOT_ID = "rise-view"


class RemoteError(Exception):
    """The server could not be asked, or refused: the message says what to do."""


def served_scene(
    config: ViewConfig, frame: RGBD, noise: np.ndarray | None, base_from_camera: np.ndarray | None
) -> ViewScene:
    """Ask the server about `frame` (with `noise`, else `config.seed`) and assemble what it saw."""
    assert config.server is not None and config.transport is not None  # ViewConfig checked and filled them
    server = Server(config.transport, config.server, config.token, config.key_prefix, config.timeout)
    try:
        target = connect(server)
    except ConnectError as exc:
        raise RemoteError(str(exc)) from None
    try:
        return _ask(config, target, frame, noise, base_from_camera)
    finally:
        target.close()


def _ask(
    config: ViewConfig, target: Target, frame: RGBD, noise: np.ndarray | None, base: np.ndarray | None
) -> ViewScene:
    where = f"rise-serve at {target.address}" + (f" ({target.prefix})" if target.prefix else "")
    meta = target.metadata
    if SCENE not in meta.inputs.get("want", ()):  # servers before the flag ignore it: say so before sending
        raise RemoteError(
            f"{where} is too old to return what its encoder got (its metadata offers no 'want'); "
            "upgrade it, or run rise-view --ckpt with its checkpoint"
        )
    processing = ProcessingConfig.from_dict(meta.processing)
    request = InferRequest(
        request_id=f"view-{uuid.uuid4().hex[:12]}",
        robot_id=ROBOT_ID,
        frame=frame,
        seed=None if noise is not None else config.seed,
        noise=noise,
        want=(SCENE,),
    )
    transport = target.make_transport("rise-view")
    started = time.monotonic()
    try:
        body = transport.infer(encode_request(request), config.timeout)
        reply = decode_reply(body)
    except TransportError as exc:
        raise RemoteError(f"{where} did not answer: {exc}") from None
    except ProtocolError as exc:
        raise RemoteError(f"{where} answered with a message rise-view cannot read: {exc.message}") from None
    finally:
        transport.close()
    round_trip_ms = (time.monotonic() - started) * 1e3
    origin: list[tuple[str, str]] = [("server", target.address), ("transport", str(config.transport))]
    if target.prefix:
        origin.append(("key prefix", target.prefix))
    origin += [("model", f"{meta.model_name} {meta.model_id[:12]}"), ("request id", request.request_id)]
    title = f"{where}, {config.frames.name if config.frames else ''} #{config.index}"
    if isinstance(reply, ErrorReply):
        return _refused(reply, where, frame, processing, origin, title, base)
    if reply.scene is None:
        raise RemoteError(f"{where} answered without the scene it was asked for: it is too old; upgrade it")
    origin += _timing_rows(reply, round_trip_ms)
    diagnostics = reply.diagnostics or add_model_counts(
        measure_input(frame, processing), len(reply.scene.points), reply.chunk.num_tokens
    )
    return scene_view(frame, reply.scene, reply.chunk.actions, processing, diagnostics, title, base, tuple(origin))


def _refused(
    reply: ErrorReply,
    where: str,
    frame: RGBD,
    processing: ProcessingConfig,
    origin: list[tuple[str, str]],
    title: str,
    base: np.ndarray | None,
) -> ViewScene:
    """An empty crop is drawn (that is the frame to look at, as without --server); any other refusal is an error."""
    if reply.code is ErrorCode.EMPTY_WORKSPACE and reply.diagnostics is not None:
        print(f"rise-view: the server did not run the model: {reply.message}", file=sys.stderr)
        empty = Scene(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.int32), 1.0)
        actions = np.zeros((0, 10))
        return scene_view(frame, empty, actions, processing, reply.diagnostics, title, base, tuple(origin))
    hint = {
        ErrorCode.UNAUTHORIZED: "; pass the server's token with --token (or $RISE_SERVE_TOKEN)",
        ErrorCode.OVERLOADED: f"; retry in {reply.retry_after_ms or 1000} ms or ask another replica",
        ErrorCode.DEADLINE_EXCEEDED: "; retry when the server is less busy",
    }.get(reply.code, "")
    raise RemoteError(f"{where} refused the frame ({reply.code.value}): {reply.message}{hint}")


def _timing_rows(reply: InferReply, round_trip_ms: float) -> list[tuple[str, str]]:
    t = reply.timings
    server_ms = (reply.server_send_time - reply.server_receive_time) * 1e3
    model_ms = t.encoder + t.transformer + t.diffusion
    return [
        ("round trip", f"{round_trip_ms:.0f} ms"),
        ("server time", f"{server_ms:.0f} ms (queue {t.queue_wait:.0f})"),
        ("server stages", f"prep {t.decode + t.preprocess:.0f}, model {model_ms:.0f} ms"),
        ("batch size", f"{t.batch_size}"),
    ]
