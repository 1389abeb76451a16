"""rise-view --server and the `want: ["scene"]` request flag, against the suite's shared rise-serve.

What the server says its encoder got is checked against the official pipeline's own outputs
for the same frame (the golden file: cropped cloud, encoder cells, tokens and actions for the
golden noise), not against our own preprocessing.
"""

from __future__ import annotations

import json
import re
import shutil

import msgpack
import numpy as np
import pytest
from helpers import GOLDEN_PREFIX, GOLDEN_TOKEN
from PIL import Image

from rise_serve.export import view_cli
from rise_serve.export.ply import TRAJECTORY_SAMPLES
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.scene import Scene
from rise_serve.protocol.transport import HttpTransport, ZenohTransport
from rise_serve.protocol.wire import ErrorCode, ErrorReply, InferReply, InferRequest, decode_reply, encode_request

DPI = 40
# every field of a chunk reply before the flag existed: a request without it gets exactly these
CHUNK_FIELDS = {
    "v", "type", "request_id", "model_id", "frame", "layout", "actions", "num_tokens",
    "timings", "server_receive_time", "server_send_time", "diagnostics",
}  # fmt: skip


@pytest.fixture(scope="module")
def frame(frames_dir):
    return RecordedFrames(frames_dir).frame(0)  # the golden file's frame


def endpoint(server, transport: str) -> str:
    return server.url if transport == "http" else server.zenoh_endpoint


def ask(server, transport: str, payload: bytes) -> bytes:
    t = (
        HttpTransport(server.url, GOLDEN_TOKEN)
        if transport == "http"
        else ZenohTransport(GOLDEN_PREFIX, (server.zenoh_endpoint,), GOLDEN_TOKEN)
    )
    try:
        return t.infer(payload, 120)
    finally:
        t.close()


def official_cells(golden) -> set[tuple[int, ...]]:
    stride = int(golden["encoder_tensor_stride"][0])
    return {tuple(c) for c in (golden["encoder_C"][:, 1:] // stride).tolist()}


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_rise_view_draws_what_the_live_server_computed(golden_server, frames_dir, golden, tmp_path, capsys, transport):
    noise, out, ply = tmp_path / "noise.npy", tmp_path / "view.png", tmp_path / "view.ply"
    np.save(noise, golden["noise"][0])
    args = ["--server", endpoint(golden_server, transport), "--token", GOLDEN_TOKEN, "--frames", str(frames_dir)]
    args += ["--noise", str(noise), "--out", str(out), "--ply", str(ply), "--dpi", str(DPI)]
    if transport == "zenoh":
        args += ["--transport", "zenoh"]
    assert view_cli.main(args) == 0
    printed = capsys.readouterr().out
    found = re.search(r"(\d+) of (\d+) points in the workspace, (\d+) voxels, (\d+) token cells, (\d+) tokens", printed)
    assert found, printed
    _, _, voxels, cells, tokens = map(int, found.groups())
    assert voxels == len(golden["cloud"]) and tokens == int(golden["num_tokens"])
    assert cells == len(official_cells(golden))
    request_id = re.search(r"request id (view-[0-9a-f]+)", printed).group(1)
    assert f"transport {transport}" in printed and request_id in golden_server.log()
    assert Image.open(out).size[0] == 19 * DPI
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(ply))
    xyz = np.asarray(cloud.points)
    # the official cropped, voxelised cloud, row for row, then the trajectory through the official actions
    np.testing.assert_allclose(xyz[:voxels], golden["cloud"][:, :3], atol=1e-6, rtol=0)
    steps = xyz[voxels:][::TRAJECTORY_SAMPLES]
    np.testing.assert_allclose(steps, golden["actions_camera"][:, :3], atol=1e-4, rtol=0)


def test_the_scene_is_only_sent_when_asked_and_a_bad_want_is_refused(golden_server, frame, golden):
    def request(**extra) -> bytes:
        message = msgpack.unpackb(encode_request(InferRequest("scene-check", "robot-scene", frame, seed=3)))
        return msgpack.packb({**message, **extra}, use_bin_type=True)

    plain = ask(golden_server, "http", request())
    assert set(msgpack.unpackb(plain)) == CHUNK_FIELDS
    asked = ask(golden_server, "zenoh", request(want=["scene"]))
    assert set(msgpack.unpackb(asked)) == CHUNK_FIELDS | {"scene"}
    plain_reply, reply = decode_reply(plain), decode_reply(asked)
    assert isinstance(plain_reply, InferReply) and isinstance(reply, InferReply) and reply.scene is not None
    np.testing.assert_array_equal(reply.chunk.actions, plain_reply.chunk.actions)  # same seed, same actions
    scene: Scene = reply.scene
    assert scene.points.dtype == np.float32 and scene.colors.dtype == np.uint8
    assert len(scene.points) == reply.diagnostics.voxels == len(golden["cloud"])
    official_rgb = golden["cloud"][:, 3:] * golden["img_std"] + golden["img_mean"]
    np.testing.assert_allclose(scene.colors / 255.0, official_rgb, atol=0.5 / 255 + 1e-6, rtol=0)
    assert {tuple(c) for c in scene.token_cells.tolist()} == official_cells(golden)
    assert scene.cell_size == pytest.approx(float(golden["voxel_size"]) * int(golden["encoder_tensor_stride"][0]))
    for bad in ("scene", ["scene", 3], ["cloud"], ["scene"] * 9):
        refused = decode_reply(ask(golden_server, "http", request(want=bad)))
        assert isinstance(refused, ErrorReply) and refused.code is ErrorCode.BAD_REQUEST, bad
        assert "want" in refused.message and refused.request_id == "scene-check"


def test_rise_view_says_in_one_line_when_the_server_refuses(golden_server, frames_dir, tmp_path, capsys):
    args = ["--server", golden_server.url, "--frames", str(frames_dir), "--out", str(tmp_path / "v.png")]
    assert view_cli.main([*args, "--token", "wrong"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and error[0].startswith("rise-view: error: "), error
    assert "refused the token" in error[0] and "--token" in error[0]
    assert not (tmp_path / "v.png").exists()


def test_a_frame_the_server_cannot_crop_is_still_drawn_with_its_warning(golden_server, frames_dir, tmp_path, capsys):
    wrong = tmp_path / "frames"  # millimetres read as metres: nothing within the 3 m truncation
    for part in ("color", "depth"):
        (wrong / part).mkdir(parents=True)
        shutil.copy(frames_dir / part / "000000.png", wrong / part)
    meta = json.loads((frames_dir / "intrinsics.json").read_text())
    (wrong / "intrinsics.json").write_text(json.dumps({**meta, "depth_scale": 1.0}))
    out = tmp_path / "v.png"
    args = ["--server", golden_server.url, "--token", GOLDEN_TOKEN, "--frames", str(wrong), "--out", str(out)]
    assert view_cli.main([*args, "--dpi", str(DPI)]) == 0
    captured = capsys.readouterr()
    assert "the server did not run the model" in captured.err and "warning depth_scale:" in captured.out
    assert "0 voxels, 0 token cells" in captured.out and out.read_bytes().startswith(b"\x89PNG")
