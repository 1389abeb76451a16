"""openpi's own client (openpi-client from PyPI) against a real rise-serve process's WebSocket front-end.

The actions are checked against the same frame sent over HTTP with our own client, an
independent path through the server; errors must reach openpi's caller as our structured error
(openpi's client raises RuntimeError on a text frame) and leave the connection usable.
"""

from __future__ import annotations

import json
import re
import time

import httpx
import msgpack
import numpy as np
import pytest
from helpers import ServerProcess, free_port
from malformed import leaks_internals

from rise_serve.client.policy_client import PolicyClient
from rise_serve.protocol.frames import RGBD
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import HttpTransport
from rise_serve.protocol.wire import InferReply

openpi_client = pytest.importorskip(
    "openpi_client.websocket_client_policy",
    reason="openpi-client is installed without its numpy<2 pin: pip install --no-deps openpi-client==0.1.2",
)
from openpi_client.action_chunk_broker import ActionChunkBroker  # noqa: E402
from websockets.exceptions import InvalidStatus  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

TOKEN = "openpi-s3cret"
# websockets 17.1+ deprecates what openpi's client does (connect() outside a `with`); it still works
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture(scope="module")
def server(golden_ckpt, golden_bundle, tmp_path_factory):
    port = free_port()
    process = ServerProcess(
        golden_ckpt,
        tmp_path_factory.mktemp("openpi-server"),
        "--websocket",
        f"127.0.0.1:{port}",
        "--token",
        TOKEN,
        "--max-delay-ms",
        "0",
        "--max-wait-ms",  # admission out of reach, as for the suite's golden server: behaviour, not speed
        "600000",
        zenoh=False,
    )
    process.ws_port = port  # type: ignore[attr-defined]
    process.start(wait_ready=False)
    # Until the model is warm the WebSocket port refuses connections (openpi's server only listens
    # once its policy is loaded), while HTTP holds requests while it loads, then answers /readyz with 503.
    process.seen_while_warming = []  # type: ignore[attr-defined]
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            ws = _healthz(f"http://127.0.0.1:{port}/healthz")
            ready = _healthz(f"{process.url}/readyz")
            if ws == 200:
                assert ready == 200, "the WebSocket listened before the server was ready"
                break
            process.seen_while_warming.append((ws, ready))  # type: ignore[attr-defined]
            time.sleep(0.05)
        else:
            raise TimeoutError(process.log())
        yield process
    finally:
        process.stop()


def _healthz(url: str) -> int | str:
    try:
        return httpx.get(url, timeout=2).status_code
    except httpx.ConnectError:
        return "refused"
    except httpx.TimeoutException:  # HTTP listens before the model loads: the request waits in the backlog
        return "waiting"


@pytest.fixture(scope="module")
def frame(frames_dir) -> RGBD:
    return RecordedFrames(frames_dir).frame(3)


@pytest.fixture(scope="module")
def policy(server):
    return openpi_client.WebsocketClientPolicy("127.0.0.1", server.ws_port, api_key=TOKEN)


def observation(frame: RGBD, **extra) -> dict:
    k = frame.intrinsics
    return {
        "observation/image": frame.color,
        "observation/depth": frame.depth,
        "observation/intrinsics": np.array([k.fx, k.fy, k.cx, k.cy]),
        "prompt": "pick up the cup",  # another policy's key: ignored
        **extra,
    }


def structured_error(exc: RuntimeError) -> dict:
    """openpi's client raises RuntimeError('Error in inference server:\\n<text frame>')."""
    head, _, text = str(exc).partition("\n")
    assert head == "Error in inference server:", str(exc)
    return json.loads(text)


def over_http(server, frame: RGBD, seed: int) -> np.ndarray:
    client = PolicyClient(HttpTransport(server.url, TOKEN), "robot-http", timeout=120)
    try:
        result = client.infer(frame, seed=seed)
    finally:
        client.close()
    assert isinstance(result.reply, InferReply), result.reply
    return result.reply.chunk.actions


def test_listens_only_once_ready_and_healthz_answers_like_openpi(server):
    warming = server.seen_while_warming
    assert all(ws == "refused" for ws, _ in warming), warming
    healthz = httpx.get(f"http://127.0.0.1:{server.ws_port}/healthz", timeout=5)
    assert healthz.status_code == 200 and healthz.text.strip() == "OK"


def test_openpi_client_gets_the_actions_http_gets_for_the_same_frame_and_seed(server, policy, frame):
    metadata = policy.get_server_metadata()
    assert metadata["type"] == "metadata" and metadata["horizon"] == 20 and metadata["action_dim"] == 10
    assert metadata["model_name"] == "golden"

    result = policy.infer(observation(frame, seed=5, robot_id="arm-openpi"))
    actions = result["actions"]
    assert isinstance(actions, np.ndarray) and actions.shape == (20, 10) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, over_http(server, frame, seed=5), atol=1e-6, rtol=0)
    assert result["layout"] == ["x", "y", "z", "r00", "r01", "r02", "r10", "r11", "r12", "width"]
    assert result["model_id"] == metadata["model_id"] and result["frame"] == "camera"
    assert result["server_timing"]["infer_ms"] >= result["policy_timing"]["infer_ms"] > 0
    assert f"request_id={result['request_id']} robot=arm-openpi ok" in server.log(), "logs carry request ids"

    # the 3x3 camera matrix is the same camera as [fx, fy, cx, cy]
    k = frame.intrinsics
    matrix = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
    same = policy.infer(observation(frame, seed=5, **{"observation/intrinsics": matrix}))
    np.testing.assert_allclose(same["actions"], actions, atol=1e-6, rtol=0)

    # depth_scale is used, not ignored: a different scale is a different scene, equal to HTTP's
    halved = RGBD(frame.color, frame.depth, frame.intrinsics, depth_scale=0.0008)
    scaled = policy.infer(observation(frame, seed=5, **{"observation/depth_scale": 0.0008}))["actions"]
    np.testing.assert_allclose(scaled, over_http(server, halved, seed=5), atol=1e-6, rtol=0)
    assert not np.allclose(scaled, actions, atol=1e-3)


def test_openpi_chunk_broker_steps_through_one_chunk(policy, frame):
    chunk = policy.infer(observation(frame, seed=9))["actions"]
    broker = ActionChunkBroker(policy, action_horizon=20)
    steps = [broker.infer(observation(frame, seed=9))["actions"] for _ in range(3)]
    np.testing.assert_allclose(np.stack(steps), chunk[:3], atol=1e-6, rtol=0)


def test_malformed_observations_yield_our_structured_errors_and_the_connection_survives(policy, frame):
    small = RGBD(frame.color[::4, ::4].copy(), frame.depth[::4, ::4].copy(), frame.intrinsics)
    cases = {
        "observation/depth": ({"observation/depth": None}, "bad_request"),
        "float32": ({"observation/depth": small.depth.astype(np.float32)}, "bad_request"),
        "observation/intrinsics": ({"observation/intrinsics": [1.0, 2.0]}, "bad_request"),
        "noise": ({"noise": np.zeros((3, 10), np.float32)}, "bad_request"),
        "float32 array": ({"noise": np.zeros((20, 10), np.int64)}, "bad_request"),  # never cast silently
        "1x1 pixels": (
            {"observation/image": np.zeros((0, 0, 3), np.uint8), "observation/depth": np.zeros((0, 0), np.uint16)},
            "bad_request",
        ),  # the connection was closed with 1011
        "pinhole camera matrix": (
            {"observation/intrinsics": np.array([[600.0, 0, 320], [0, 600, 180], [0, 0, 5]])},
            "bad_request",
        ),  # taken as fx, fy, cx, cy
        "workspace": ({"observation/depth": np.full_like(small.depth, 2900)}, "empty_workspace"),
    }
    for needle, (change, code) in cases.items():
        obs = {key: value for key, value in {**observation(small, seed=0), **change}.items() if value is not None}
        with pytest.raises(RuntimeError) as caught:
            policy.infer(obs)
        error = structured_error(caught.value)
        assert error["type"] == "error" and error["code"] == code, error
        assert needle in error["message"], error
        assert error["request_id"].startswith("ws"), error
    good = policy.infer(observation(small, seed=0))  # the same connection still serves
    assert good["actions"].shape == (20, 10)


def test_frames_that_are_not_observations(server):
    headers = {"Authorization": f"Bearer {TOKEN}"}  # the other accepted form of the token
    with connect(f"ws://127.0.0.1:{server.ws_port}", additional_headers=headers, max_size=None) as ws:
        assert msgpack.unpackb(ws.recv())["type"] == "metadata"
        huge = {b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [2**40, 0, 2**40]}
        nan_integer = {b"__npgeneric__": True, b"data": float("nan"), b"dtype": "<i8"}
        for frame in (
            "a text frame",
            b"\xc1 not msgpack",
            b"\xc1\xc1",
            msgpack.packb([1, 2, 3]),
            msgpack.packb({"observation/image": 1})[:-1],  # cut short
            msgpack.packb({"observation/image": huge}),
            msgpack.packb({"seed": nan_integer}),
        ):
            ws.send(frame)
            reply = ws.recv()
            assert isinstance(reply, str) and json.loads(reply)["code"] == "bad_request", reply
            # our words, not the msgpack or numpy library's
            message = json.loads(reply)["message"]
            assert leaks_internals(message) == [] and not re.search(r"Unpack|incomplete input|too big|\(\)", message)


def test_the_token_is_checked_at_the_handshake(server):
    for api_key, reason in ((None, "missing access token"), ("wrong", "wrong access token")):
        with pytest.raises(InvalidStatus) as caught:
            openpi_client.WebsocketClientPolicy("127.0.0.1", server.ws_port, api_key=api_key)
        response = caught.value.response
        assert response.status_code == 401
        error = json.loads(bytes(response.body))
        assert error["code"] == "unauthorized" and reason in error["message"], error
