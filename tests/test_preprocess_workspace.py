"""The `workspace` preprocessing gives open3d's cloud, bit for bit, up to row order.

open3d itself is the oracle (a test dependency only): after sorting both clouds' rows the
same way, every float32 feature and int32 coordinate must be equal. Boxes that cut through the
scene put many voxels on the crop's edge, where a wrong margin would change a mean.
"""

from __future__ import annotations

import numpy as np
import pytest

from rise_serve.client.sim.world import SimConfig, Tabletop
from rise_serve.model.cloud import Cloud
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.preprocess import make_preprocessor
from rise_serve.model.preprocess_workspace import WorkspacePreprocessor
from rise_serve.protocol.recordings.reader import RecordedFrames

OFFICIAL = ProcessingConfig()
# A box through the middle of the real bin scene (0.3-0.6 m away, nearer as the camera
# approaches), cutting every frame's cloud on all six faces; and the demo recipe's crop.
CUT = ProcessingConfig(workspace_min=(-0.12, -0.08, 0.34), workspace_max=(0.12, 0.08, 0.55))
TABLETOP = ProcessingConfig(workspace_min=(-0.35, -0.15, 0.3), workspace_max=(0.35, 0.155, 1.0))


def sorted_rows(cloud: Cloud) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort(cloud.feats.T[::-1])
    return cloud.feats[order], cloud.coords[order]


def assert_same_up_to_order(ours: Cloud, theirs: Cloud) -> None:
    (our_feats, our_coords), (their_feats, their_coords) = sorted_rows(ours), sorted_rows(theirs)
    assert np.array_equal(our_feats, their_feats) and np.array_equal(our_coords, their_coords)


@pytest.mark.parametrize("index", (0, 15, 29))
@pytest.mark.parametrize("config", (OFFICIAL, CUT), ids=("official-box", "cut-box"))
def test_real_frames_match_open3d_up_to_row_order(frames_dir, index, config):
    frame = RecordedFrames(frames_dir).frame(index)
    ours = make_preprocessor("workspace").frame(frame, config)
    theirs = make_preprocessor("open3d").frame(frame, config)
    assert len(ours) > 1000
    assert_same_up_to_order(ours, theirs)
    if config is CUT:
        assert not np.array_equal(ours.feats, theirs.feats), "pixel order is not open3d's: the test must sort"


@pytest.mark.parametrize("seed", (1_000_000, 1_000_001))
def test_simulated_tabletop_frames_match_open3d_up_to_row_order(seed):
    frame = Tabletop(SimConfig(), seed).render()
    ours = make_preprocessor("workspace").frame(frame, TABLETOP)
    theirs = make_preprocessor("open3d").frame(frame, TABLETOP)
    assert 500 < len(ours) < 5000  # the blocks and the gripper; the table is left out
    assert_same_up_to_order(ours, theirs)


def test_point_arrays_match_open3d_up_to_row_order():
    rng = np.random.default_rng(4)
    xyz = rng.normal(scale=0.2, size=(200_000, 3)) + np.array([0.0, 0.0, 0.45])
    cloud = np.concatenate([xyz, rng.random((len(xyz), 3))], axis=1).astype(np.float32)
    ours = make_preprocessor("workspace").points(cloud, CUT)
    assert len(ours) > 5000
    assert_same_up_to_order(ours, make_preprocessor("open3d").points(cloud, CUT))


def test_a_box_that_misses_the_scene_gives_an_empty_cloud(frames_dir):
    frame = RecordedFrames(frames_dir).frame(0)
    far = ProcessingConfig(workspace_min=(-0.5, -0.5, 2.0), workspace_max=(0.5, 0.5, 2.5))
    cloud = make_preprocessor("workspace").frame(frame, far)
    assert cloud.feats.shape == (0, 6) and cloud.coords.shape == (0, 3)


@pytest.mark.parametrize(
    ("source", "config"),
    [("real-0", OFFICIAL), ("real-0", CUT), ("real-29", CUT), ("sim", TABLETOP), ("sim", OFFICIAL)],
    ids=("real-0-official", "real-0-cut", "real-29-cut", "sim-tabletop", "sim-official"),
)
def test_the_compiled_pass_gives_the_numpy_pass_rows_in_its_order(frames_dir, source, config):
    # averaging every voxel in C and cropping after keeps the near-box voxels' sums and their
    # first-pixel order: the same cloud as averaging only near-box voxels, bit for bit and in order
    if source == "sim":
        frame = Tabletop(SimConfig(), 1_000_002).render()
    else:
        frame = RecordedFrames(frames_dir).frame(int(source.split("-")[1]))
    compiled = WorkspacePreprocessor(compiled=True).frame(frame, config)
    replayed = WorkspacePreprocessor(compiled=False).frame(frame, config)
    assert len(compiled) > 0
    assert np.array_equal(compiled.feats, replayed.feats) and np.array_equal(compiled.coords, replayed.coords)
