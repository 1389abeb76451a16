"""The exact preprocessing replays open3d 0.20 bit for bit: rows and row order.

open3d itself is the oracle (a test dependency only): the back-projection, the voxel means
and the final cloud are compared with `np.array_equal`, i.e. every bit and the order.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rise_serve.model import preprocess_open3d as o3d_path
from rise_serve.model import voxel_kernel
from rise_serve.model.backproject import FrameBlocks, backproject, bounds_from_extremes
from rise_serve.model.cloud import finish_cloud
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.preprocess import make_preprocessor
from rise_serve.model.preprocess_exact import ExactPreprocessor
from rise_serve.model.voxel_grid import Grid, _first_occurrence, voxel_down_sample, voxel_means
from rise_serve.protocol.frames import RGBD
from rise_serve.protocol.recordings.reader import RecordedFrames

CONFIG = ProcessingConfig()
# Every sixth frame and the last: the camera approaches the bin, so near, middle and far scenes
# (19 k down to 8 k voxels). bench/preprocess_speed.py checks all 30 frames on every run.
FRAME_INDICES = (0, 6, 12, 18, 24, 29)


@pytest.fixture(scope="module")
def frames(frames_dir) -> RecordedFrames:
    return RecordedFrames(frames_dir)


def rows(points: np.ndarray, colors: np.ndarray) -> np.ndarray:
    return np.concatenate([points, colors], axis=1)


@pytest.mark.parametrize("index", FRAME_INDICES)
def test_frame_is_bit_identical_to_open3d(frames, index):
    frame = frames.frame(index)
    reference = o3d_path.rgbd_to_points(frame, CONFIG)
    points, colors = backproject(frame, CONFIG.depth_trunc)
    assert np.array_equal(rows(points.T, colors.T), rows(np.asarray(reference.points), np.asarray(reference.colors)))
    # the grid origin comes from column / row depth extremes, not from the points themselves
    low, high = FrameBlocks(frame, CONFIG.depth_trunc).bounds()
    assert np.array_equal(low, points.min(axis=1)) and np.array_equal(high, points.max(axis=1))

    down = voxel_down_sample(points, colors, CONFIG.voxel_size)
    assert np.array_equal(rows(down.points, down.colors), rows(*o3d_path.down_sample(reference, CONFIG)))

    ours, theirs = make_preprocessor("exact").frame(frame, CONFIG), make_preprocessor("open3d").frame(frame, CONFIG)
    assert len(ours) > 5000
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


def test_depth_truncation_compares_in_float64(frames):
    # float32(0.45) is just below 0.45, and 450 mm becomes exactly that float32 depth: open3d
    # keeps it (0.44999999 < 0.45 in float64), a float32 comparison with 0.45 would drop it.
    frame = frames.frame(0)
    edge = np.float32(0.45)
    assert float(edge) < 0.45 and np.float32(450 * frame.depth_scale) == edge
    at_edge = int((frame.depth == 450).sum())
    assert at_edge > 100, "the frame must have depths of exactly 0.45 m"
    metres = frame.depth_metres()
    float32_count = int(((metres > 0) & (metres < edge)).sum())
    config = ProcessingConfig(depth_trunc=0.45)
    assert len(o3d_path.rgbd_to_points(frame, config).points) == float32_count + at_edge
    assert backproject(frame, config.depth_trunc)[0].shape[1] == float32_count + at_edge
    ours, theirs = make_preprocessor("exact").frame(frame, config), make_preprocessor("open3d").frame(frame, config)
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


def test_empty_depth_gives_an_empty_cloud(frames):
    frame = frames.frame(0)
    blank = RGBD(color=frame.color, depth=np.zeros_like(frame.depth), intrinsics=frame.intrinsics)
    ours, theirs = make_preprocessor("exact").frame(blank, CONFIG), make_preprocessor("open3d").frame(blank, CONFIG)
    assert len(ours) == len(theirs) == 0
    assert ours.feats.shape == (0, 6) and ours.coords.shape == (0, 3)


def synthetic_cloud(seed: int, n: int, spread: float, offset: float) -> np.ndarray:
    """[N, 6] float32 camera-frame points (negative coordinates included) with colours."""
    rng = np.random.default_rng(seed)
    xyz = rng.normal(scale=spread, size=(n, 3)) + offset
    return np.concatenate([xyz, rng.random((n, 3))], axis=1).astype(np.float32)


@pytest.mark.parametrize(
    ("n", "spread", "offset", "min_voxels"),
    [
        (10_000, 0.3, -0.2, 9_000),  # almost every point its own voxel: 9 rehashes
        (400_000, 0.25, 0.1, 300_000),  # 386 k voxels: 15 rehashes, the last to 712 697 buckets
        (2_000_000, 0.03, -0.05, 40_000),  # dense: ~50 points per voxel, in random order
    ],
)
def test_point_arrays_are_bit_identical_to_open3d(n, spread, offset, min_voxels):
    cloud = synthetic_cloud(n, n, spread, offset)
    reference = o3d_path.down_sample(o3d_path.array_to_points(cloud), CONFIG)
    xyz = np.ascontiguousarray(cloud[:, :3].T, dtype=np.float64)
    rgb = np.ascontiguousarray(cloud[:, 3:].T, dtype=np.float64)
    down = voxel_down_sample(xyz, rgb, CONFIG.voxel_size)
    assert len(down) >= min_voxels
    assert np.array_equal(rows(down.points, down.colors), rows(*reference))


def test_point_array_path_gives_the_open3d_cloud():
    cloud = synthetic_cloud(7, 60_000, 0.2, 0.3)
    ours, theirs = make_preprocessor("exact").points(cloud, CONFIG), make_preprocessor("open3d").points(cloud, CONFIG)
    assert len(ours) > 1000
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


def test_points_on_voxel_boundaries():
    # Coordinates on a 2.5 mm lattice put many points exactly on open3d's cell walls (the
    # origin sits half a voxel below the minimum), where floor() decides the voxel.
    rng = np.random.default_rng(3)
    xyz = rng.integers(-40, 40, size=(30_000, 3)) * 0.0025
    cloud = np.concatenate([xyz, rng.random((30_000, 3))], axis=1)
    reference = o3d_path.down_sample(o3d_path.array_to_points(cloud), CONFIG)
    down = voxel_down_sample(np.ascontiguousarray(xyz.T), np.ascontiguousarray(cloud[:, 3:].T), CONFIG.voxel_size)
    assert np.array_equal(rows(down.points, down.colors), rows(*reference))


def test_refuses_what_open3d_refuses():
    points = np.array([[0.0, 0.0, 0.0], [3e7, 0.0, 0.0]]).T  # 3e7 m / 5 mm voxels overflow int
    with pytest.raises(ValueError, match="too small"):
        voxel_down_sample(np.ascontiguousarray(points), np.zeros((3, 2)), CONFIG.voxel_size)


def test_grids_too_large_to_pack_are_refused_with_the_alternative():
    # 2^53 cells and more do not pack exactly into a float64 key: say which strategy still works
    with pytest.raises(ValueError, match="--preprocess open3d"):
        Grid(np.zeros(3), np.full(3, 2e3), 0.005)  # 400 001^3 cells
    assert Grid(np.zeros(3), np.full(3, 100.0), 0.005).nz == 20_001


@pytest.mark.parametrize("index", (0, 29))
def test_a_helper_thread_gives_the_same_cloud(frames, index):
    # threads=2: a helper thread finds the later half of the points' voxels and sums the
    # coordinates while the caller sums the colours; every sum still runs point by point, so
    # rows and order stay open3d's
    frame = frames.frame(index)
    two = make_preprocessor("exact", threads=2)
    ours, theirs = two.frame(frame, CONFIG), make_preprocessor("open3d").frame(frame, CONFIG)
    assert any(t.name.startswith("rise-exact") for t in threading.enumerate()), "the helper thread never ran"
    assert len(ours) > 5000
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


@pytest.mark.parametrize("points", (10_000, 400_000))  # one block (all on the helper), ten blocks
def test_a_helper_thread_gives_the_same_voxels_for_point_arrays(points):
    cloud = synthetic_cloud(11, points, 0.25, 0.1)
    reference = o3d_path.down_sample(o3d_path.array_to_points(cloud), CONFIG)
    xyz = np.ascontiguousarray(cloud[:, :3].T, dtype=np.float64)
    rgb = np.ascontiguousarray(cloud[:, 3:].T, dtype=np.float64)
    with ThreadPoolExecutor(max_workers=1) as helper:
        down = voxel_down_sample(xyz, rgb, CONFIG.voxel_size, helper)
    assert len(down) > 0.75 * points
    assert np.array_equal(rows(down.points, down.colors), rows(*reference))
    ours = make_preprocessor("exact", threads=2).points(cloud, CONFIG)
    theirs = make_preprocessor("open3d").points(cloud, CONFIG)
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


def test_thread_count_must_be_positive():
    with pytest.raises(ValueError, match="threads"):
        make_preprocessor("exact", threads=0)


@pytest.mark.parametrize("span", [50, 10**12])  # a table over the span, and a sort when it is too wide
def test_voxels_are_numbered_in_order_of_first_occurrence(span):
    rng = np.random.default_rng(span % 97)
    keys = rng.integers(0, span, size=5_000, dtype=np.int64) + 3
    expected: dict[int, int] = {}
    for key in keys.tolist():  # plain Python: a number for each new key, in order
        expected.setdefault(key, len(expected))
    numbers, firsts = _first_occurrence(keys)
    assert numbers.tolist() == [expected[k] for k in keys.tolist()]
    assert keys[firsts].tolist() == list(expected)


# ---- the compiled voxel sums (model/voxel_kernel.c) against open3d and the numpy replay ----


def test_the_compiled_voxel_sums_are_built():
    # pip install builds them where a C compiler is found; without them the exact preprocessing
    # still gives the same clouds through the numpy replay, 3-4x slower, so this install must have them
    assert voxel_kernel.available(), "model/_voxel_kernel was not built: reinstall with a C compiler (gcc or clang)"
    assert make_preprocessor("exact").compiled


def frame_means(frame: RGBD, config: ProcessingConfig, compiled: bool, threads: int) -> np.ndarray:
    """The voxel means before the workspace crop, as rows, from either implementation."""
    with ThreadPoolExecutor(max_workers=1) if threads > 1 else nullcontext() as helper:
        if compiled:
            means = voxel_kernel.frame_voxel_means(frame, config.depth_trunc, config.voxel_size, helper)
        else:
            blocks = FrameBlocks(frame, config.depth_trunc)
            if blocks.count == 0:  # no grid without points (ExactPreprocessor.frame does the same)
                return np.zeros((0, 6))
            means = voxel_means(blocks, Grid(*blocks.bounds(), config.voxel_size), helper)
    return rows(means.points, means.colors)


@pytest.mark.parametrize("threads", (1, 2))
@pytest.mark.parametrize("index", FRAME_INDICES)
def test_compiled_voxel_sums_are_bit_identical_to_open3d(frames, index, threads):
    frame = frames.frame(index)
    reference = rows(*o3d_path.down_sample(o3d_path.rgbd_to_points(frame, CONFIG), CONFIG))
    compiled = frame_means(frame, CONFIG, compiled=True, threads=threads)
    assert len(compiled) > 8000
    assert np.array_equal(compiled, reference)  # every bit, in open3d's row order
    assert np.array_equal(frame_means(frame, CONFIG, compiled=False, threads=threads), reference)
    ours = ExactPreprocessor(threads, compiled=True).frame(frame, CONFIG)
    theirs = make_preprocessor("open3d").frame(frame, CONFIG)
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


@pytest.mark.parametrize("trunc", (0.45, 0.8, 5.0))
def test_compiled_voxel_sums_with_holes_and_truncation(frames, trunc):
    # a third of the pixels without depth, scattered (runs of one voxel broken mid-row), and a
    # mirrored, non-contiguous view of the frame: the pixels open3d keeps and their order change
    frame = frames.frame(12)
    rng = np.random.default_rng(5)
    depth = np.where(rng.random(frame.depth.shape) < 0.33, 0, frame.depth).astype(np.uint16)[:, ::-1]
    holed = RGBD(color=frame.color[:, ::-1], depth=depth, intrinsics=frame.intrinsics, depth_scale=frame.depth_scale)
    config = ProcessingConfig(depth_trunc=trunc)
    reference = rows(*o3d_path.down_sample(o3d_path.rgbd_to_points(holed, config), config))
    assert len(reference) > 1000
    for threads in (1, 2):
        assert np.array_equal(frame_means(holed, config, compiled=True, threads=threads), reference)


def test_compiled_voxel_sums_of_a_frame_without_points(frames):
    frame = frames.frame(0)
    blank = RGBD(color=frame.color, depth=np.zeros_like(frame.depth), intrinsics=frame.intrinsics)
    nothing_kept = ProcessingConfig(depth_trunc=1e-9)  # below one depth unit: no uint16 value is kept
    for f, config in ((blank, CONFIG), (frame, nothing_kept)):
        cloud = ExactPreprocessor(2, compiled=True).frame(f, config)
        assert cloud.feats.shape == (0, 6) and cloud.coords.shape == (0, 3)
        assert len(o3d_path.rgbd_to_points(f, config).points) == 0


def test_compiled_false_runs_the_numpy_replay_and_true_the_compiled_pass(frames, monkeypatch):
    # which path runs, not just which flag is set: with the C pass made to fail, compiled=False still
    # gives open3d's cloud and compiled=True reaches the C pass
    def no_c_pass(*args, **kwargs):
        raise AssertionError("the compiled pass ran")

    monkeypatch.setattr(voxel_kernel, "frame_voxel_means", no_c_pass)
    frame = frames.frame(6)
    ours, theirs = (
        ExactPreprocessor(2, compiled=False).frame(frame, CONFIG),
        make_preprocessor("open3d").frame(frame, CONFIG),
    )
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)
    with pytest.raises(AssertionError, match="the compiled pass ran"):
        ExactPreprocessor(2, compiled=True).frame(frame, CONFIG)


def test_without_the_build_the_numpy_replay_runs_and_says_so(frames, monkeypatch, caplog):
    # an install where pip found no C compiler: the default falls back (one warning that says how
    # to build it), the same cloud; asking for the compiled sums there says the same
    monkeypatch.setattr(voxel_kernel, "available", lambda: False)
    with pytest.raises(RuntimeError, match="apt-get install gcc"):
        ExactPreprocessor(compiled=True)
    with caplog.at_level("WARNING"):
        fallback = ExactPreprocessor(2)
    assert not fallback.compiled
    assert any("numpy replay" in r.getMessage() and "C compiler" in r.getMessage() for r in caplog.records)
    frame = frames.frame(29)
    ours, theirs = fallback.frame(frame, CONFIG), make_preprocessor("open3d").frame(frame, CONFIG)
    assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


def test_compiled_voxel_sums_refuse_a_point_outside_their_grid(frames, monkeypatch):
    # the grid comes from the frame's own depth extremes, so every point lies in it; were that
    # ever broken, a negative voxel key must stop the pass instead of corrupting its table
    def shifted(*args):
        low, high = bounds_from_extremes(*args)
        return low + 0.5, high

    monkeypatch.setattr(voxel_kernel, "bounds_from_extremes", shifted)
    with pytest.raises(RuntimeError, match="a point outside the grid"):
        voxel_kernel.frame_voxel_means(frames.frame(0), CONFIG.depth_trunc, CONFIG.voxel_size)


def test_the_crop_compares_float32_points_with_float64_bounds_inclusively():
    # the official crop: float32 means against float64 bounds, inclusive, then ImageNet colour
    # normalisation in float64 and int32 truncation; finish_cloud compares in float32 against the
    # nearest float32 bounds inward, which must split float32 values the same way
    config = ProcessingConfig(workspace_min=(-0.12, -0.08, 0.34), workspace_max=(0.12, 0.08, 0.55))
    axes = []
    for low, high in zip(config.workspace_min, config.workspace_max, strict=True):
        assert float(np.float32(low)) != low and float(np.float32(high)) != high  # bounds between float32 values
        around = [np.float32(low), np.float32(high)]
        axes.append([np.nextafter(v, d) for v in around for d in (np.float32(-1), np.float32(1))] + around)
    points = np.array(np.meshgrid(*axes)).reshape(3, -1).T.astype(np.float64)
    colors = np.random.default_rng(2).random(points.shape)
    cloud = finish_cloud(points, colors, config)

    xyz = points.astype(np.float32)
    lo, hi = np.array(config.workspace_min), np.array(config.workspace_max)
    kept = np.all((xyz.astype(np.float64) >= lo) & (xyz.astype(np.float64) <= hi), axis=1)
    assert 0 < kept.sum() < len(points)
    rgb = (colors.astype(np.float32)[kept].astype(np.float64) - np.array(config.img_mean)) / np.array(config.img_std)
    assert np.array_equal(cloud.feats, np.concatenate([xyz[kept], rgb.astype(np.float32)], axis=1))
    assert np.array_equal(cloud.coords, (xyz[kept] / np.float32(config.voxel_size)).astype(np.int32))


@settings(max_examples=60, deadline=None)
@given(
    height=st.integers(1, 24),
    width=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
    holes=st.floats(0.0, 0.9),
    depth_scale=st.sampled_from([0.001, 0.0001, 0.000125, 0.00025]),
    trunc=st.floats(0.05, 5.0),
    voxel=st.sampled_from([0.005, 0.01, 0.0037]),
    centre=st.tuples(st.floats(-30, 70), st.floats(-30, 50)),
)
def test_compiled_and_numpy_replays_agree_on_random_frames(
    height, width, seed, holes, depth_scale, trunc, voxel, centre
):
    # small random frames (any size, holes, depth units, truncation, principal point off the
    # image, odd voxel sizes, depths in a narrow band so that voxels repeat): the compiled pass
    # and the numpy replay, both checked against open3d on real frames above, agree bit for bit
    rng = np.random.default_rng(seed)
    depth = rng.integers(1, 6000, size=(height, width)).astype(np.uint16)
    if rng.random() < 0.5:  # a narrow band: many pixels per voxel, long runs of one key
        depth = (depth % 40 + 3000).astype(np.uint16)
    depth[rng.random((height, width)) < holes] = 0
    color = rng.integers(0, 256, size=(height, width, 3)).astype(np.uint8)
    frame = RGBD(color=color, depth=depth, intrinsics=(500.0, 480.0, *centre), depth_scale=depth_scale)
    config = ProcessingConfig(depth_trunc=trunc, voxel_size=voxel)
    for threads in (1, 2):
        compiled = frame_means(frame, config, compiled=True, threads=threads)
        replayed = frame_means(frame, config, compiled=False, threads=threads)
        assert np.array_equal(compiled, replayed)
        ours, theirs = (exact_preprocessor(threads, compiled).frame(frame, config) for compiled in (True, False))
        assert np.array_equal(ours.feats, theirs.feats) and np.array_equal(ours.coords, theirs.coords)


@cache
def exact_preprocessor(threads: int, compiled: bool) -> ExactPreprocessor:
    return ExactPreprocessor(threads, compiled=compiled)  # one helper thread for all examples, not one each
