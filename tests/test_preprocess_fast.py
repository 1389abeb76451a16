"""The fast preprocessing: the exact path's voxels in key order, deterministic, bounded action drift."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed
from rise_serve.model.preprocess import make_preprocessor
from rise_serve.model.preprocess_fast import ACTION_BOUND
from rise_serve.protocol.recordings.reader import RecordedFrames

CONFIG = ProcessingConfig()


@pytest.fixture(scope="module")
def frames(frames_dir) -> RecordedFrames:
    return RecordedFrames(frames_dir)


def by_voxel(feats: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Rows sorted by (coordinates, xyz): a canonical order to compare clouds as sets."""
    return np.lexsort((*feats[:, 2::-1].T, *coords[:, ::-1].T))


@pytest.mark.parametrize("index", [0, 29])
def test_same_voxels_as_exact_in_key_order(frames, index):
    frame = frames.frame(index)
    exact, fast = make_preprocessor("exact").frame(frame, CONFIG), make_preprocessor("fast").frame(frame, CONFIG)
    assert len(fast) == len(exact) > 5000
    a, b = by_voxel(exact.feats, exact.coords), by_voxel(fast.feats, fast.coords)
    # The sums are exact integers, so the float32 means equal the exact path's (checked on all frames).
    assert np.array_equal(fast.feats[b], exact.feats[a]) and np.array_equal(fast.coords[b], exact.coords[a])
    assert not np.array_equal(fast.feats, exact.feats), "fast mode is expected to reorder the rows"


def test_deterministic_across_runs_and_threads(frames):
    frame = frames.frame(12)
    cloud = np.random.default_rng(2).normal(scale=0.2, size=(50_000, 6)).astype(np.float32)
    fast = make_preprocessor("fast")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = [fast.frame(frame, CONFIG), fast.points(cloud, CONFIG)]
        torch.set_num_threads(2)
        two, again = [fast.frame(frame, CONFIG), fast.points(cloud, CONFIG)], [fast.frame(frame, CONFIG)]
    finally:
        torch.set_num_threads(threads)
    for a, b in [*zip(one, two, strict=True), (one[0], again[0])]:
        assert np.array_equal(a.feats, b.feats) and np.array_equal(a.coords, b.coords)


def test_point_arrays_keep_the_exact_voxels():
    rng = np.random.default_rng(11)
    cloud = np.concatenate([rng.normal(scale=0.2, size=(80_000, 3)), rng.random((80_000, 3))], 1).astype(np.float32)
    exact, fast = make_preprocessor("exact").points(cloud, CONFIG), make_preprocessor("fast").points(cloud, CONFIG)
    assert len(fast) == len(exact) > 5000
    a, b = by_voxel(exact.feats, exact.coords), by_voxel(fast.feats, fast.coords)
    assert np.array_equal(fast.coords[b], exact.coords[a])
    # float64 sums in another order: a float32 mean may differ in its last bit (6e-8 m at
    # 1 m; 1 ulp of a colour is 2.7e-7 after dividing by the ImageNet std)
    np.testing.assert_allclose(fast.feats[b], exact.feats[a], rtol=0, atol=5e-7)


def test_actions_stay_within_the_measured_bound(golden_policy, frames):
    exact = EagerPipeline(golden_policy, CONFIG, preprocess="exact")
    fast = EagerPipeline(golden_policy, CONFIG, preprocess="fast")
    frame = frames.frame(0)  # the frame with the largest deviation
    draws = 4
    noise = np.stack([noise_from_seed(1000 + k, 20, 10) for k in range(draws)])
    a = exact.run([exact.prepare(frame)] * draws, noise).chunks
    b = fast.run([fast.prepare(frame)] * draws, noise).chunks
    moved = [float(np.abs(x.actions_normalized - y.actions_normalized).max()) for x, y in zip(a, b, strict=True)]
    # above parity's 1e-4 (the rows' order does change the actions) and within the measured bound
    assert all(1e-4 < m <= ACTION_BOUND for m in moved), moved
