"""Input diagnostics: numbers checked against direct computations on a real frame, and the warnings."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from rise_serve.model.config import ProcessingConfig
from rise_serve.model.diagnostics import add_model_counts, measure_input
from rise_serve.protocol.diagnostics import Diagnostics, WarningCode
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.wire import ErrorCode, ErrorReply, ProtocolError, decode_reply, encode_error
from rise_serve.server.metrics import BoundedLabels

OFFICIAL = ProcessingConfig()


@pytest.fixture(scope="module")
def frame(frames_dir) -> RGBD:
    return RecordedFrames(frames_dir).frame(0)


def rescaled(frame: RGBD, depth_scale: float) -> RGBD:
    return RGBD(frame.color, frame.depth, frame.intrinsics, depth_scale)


def direct_counts(frame: RGBD, config: ProcessingConfig) -> tuple[int, int]:
    """Back-projection written out plainly in float64: (points kept, points inside the box)."""
    z = frame.depth.astype(np.float64) * frame.depth_scale
    v, u = np.indices(frame.depth.shape)
    k = frame.intrinsics
    kept = (z > 0) & (z < config.depth_trunc)
    xyz = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=-1)[kept]
    inside = np.all((xyz >= config.workspace_min) & (xyz <= config.workspace_max), axis=1)
    return int(kept.sum()), int(inside.sum())


def test_numbers_of_a_real_frame(frame):
    d = measure_input(frame, OFFICIAL)
    depth = frame.depth
    assert d.pixels == depth.size == 1280 * 720
    assert d.depth_coverage == pytest.approx(np.count_nonzero(depth) / depth.size)
    assert 0.97 < d.depth_coverage <= 1.0  # the data set's README: 97.9-99.8 % valid pixels
    assert d.depth_median_m == pytest.approx(np.median(depth[depth > 0]) * 0.001)
    assert (d.depth_min_m, d.depth_max_m) == pytest.approx((depth[depth > 0].min() * 1e-3, depth.max() * 1e-3))
    points, inside = direct_counts(frame, OFFICIAL)
    assert d.points == points
    assert abs(d.points_in_workspace - inside) <= 1e-4 * inside  # float32 vs float64 at the box's faces
    assert d.warnings == ()  # a good tabletop frame: nothing to say


@pytest.mark.parametrize("box", [((-0.1, -0.1, 0.4), (0.2, 0.1, 0.55)), ((0.1, -0.5, 0.0), (0.5, 0.0, 0.5))])
def test_a_box_through_the_scene_counts_as_a_direct_back_projection(frame, box):
    config = ProcessingConfig(workspace_min=box[0], workspace_max=box[1])
    inside = direct_counts(frame, config)[1]
    assert 1000 < inside < 0.8 * frame.depth.size  # the box really cuts the scene
    assert abs(measure_input(frame, config).points_in_workspace - inside) <= 1e-4 * inside


def test_millimetres_sent_as_metres_warn_about_the_depth_scale(frame):
    d = measure_input(rescaled(frame, 1.0), OFFICIAL)
    assert d.depth_median_m == pytest.approx(np.median(frame.depth[frame.depth > 0]))  # hundreds of "metres"
    assert d.points == 0  # everything lies beyond depth_trunc: the server answers empty_workspace
    assert d.codes == (WarningCode.DEPTH_SCALE.value,)
    assert "depth_scale 0.001" in d.warnings[0].message


def test_a_depth_scale_too_small_warns_too(frame):
    d = measure_input(rescaled(frame, 1e-5), OFFICIAL)  # 3-6 mm: every point still inside the box
    assert d.codes == (WarningCode.DEPTH_SCALE.value,)
    assert d.points_in_workspace == d.points > 0


def test_a_workspace_that_misses_the_scene_warns(frame):
    far_box = ProcessingConfig(workspace_min=(-0.5, -0.5, 1.0), workspace_max=(0.5, 0.5, 2.0))  # scene is at 0.3-0.6 m
    d = measure_input(frame, far_box)
    assert d.points_in_workspace == direct_counts(frame, far_box)[1] == 0
    assert d.codes == (WarningCode.FEW_POINTS_IN_WORKSPACE.value,)
    assert "workspace" in d.warnings[0].message


def test_few_tokens_warn_once_the_encoder_ran(frame):
    d = measure_input(frame, OFFICIAL)
    assert add_model_counts(d, voxels=4000, tokens=80).codes == ()
    few = add_model_counts(d, voxels=12, tokens=2)
    assert (few.voxels, few.tokens, few.codes) == (12, 2, (WarningCode.FEW_TOKENS.value,))


def test_a_model_trained_on_few_tokens_lowers_the_warning_threshold(frame):
    from rise_serve.model.diagnostics import FEW_TOKENS, few_tokens_below

    assert few_tokens_below(None) == few_tokens_below({}) == FEW_TOKENS == 5
    assert few_tokens_below({"tokens_per_sample": {"min": 3, "median": 7, "max": 12}}) == 3
    assert few_tokens_below({"tokens_per_sample": {"min": 40}}) == FEW_TOKENS  # never above the general floor
    assert few_tokens_below({"tokens_per_sample": {"min": 0}}) == few_tokens_below({"tokens_per_sample": None}) == 5
    d = measure_input(frame, OFFICIAL)
    assert add_model_counts(d, voxels=1200, tokens=4, few_tokens=3).codes == ()
    few = add_model_counts(d, voxels=1200, tokens=2, few_tokens=3)
    assert few.codes == (WarningCode.FEW_TOKENS.value,) and "fewer than 3" in few.warnings[0].message


def test_intrinsics_of_another_resolution_warn(frame):
    half = RGBD(frame.color[::2, ::2].copy(), frame.depth[::2, ::2].copy(), frame.intrinsics, 0.001)
    assert WarningCode.INTRINSICS_SIZE.value in measure_input(half, OFFICIAL).codes
    k = frame.intrinsics
    scaled = Intrinsics(k.fx / 2, k.fy / 2, k.cx / 2, k.cy / 2)
    assert WarningCode.INTRINSICS_SIZE.value not in measure_input(RGBD(half.color, half.depth, scaled), OFFICIAL).codes


def test_a_raw_cloud_has_no_depth_numbers():
    points = np.array([[0.0, 0.0, 0.5, 1, 1, 1], [3.0, 0.0, 0.5, 1, 1, 1]], dtype=np.float32)
    d = measure_input(points, OFFICIAL)
    assert (d.points, d.points_in_workspace, d.pixels, d.depth_median_m, d.depth_coverage) == (2, 1, None, None, None)


def test_diagnostics_travel_in_error_replies_and_bad_ones_are_refused(frame):
    d = add_model_counts(measure_input(rescaled(frame, 1.0), OFFICIAL), voxels=0, tokens=None)
    reply = decode_reply(encode_error(ErrorReply(ErrorCode.EMPTY_WORKSPACE, "empty", "r1", diagnostics=d)))
    assert isinstance(reply, ErrorReply) and reply.diagnostics == d
    assert Diagnostics.from_message(d.to_message()) == d
    with pytest.raises(ValueError, match="points"):
        Diagnostics.from_message({**d.to_message(), "points": -1})
    bad = {"v": 1, "type": "error", "code": "empty_workspace", "message": "", "diagnostics": {"points": "many"}}
    with pytest.raises(ProtocolError, match="diagnostics"):
        decode_reply(msgpack.packb(bad))


def test_robot_labels_are_bounded():
    labels = BoundedLabels(2)
    assert [labels(r) for r in ("a", "b", "c", "a", "d")] == ["a", "b", "other", "a", "other"]
