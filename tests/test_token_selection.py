"""Samples with more than 100 encoder cells keep the cells MinkowskiEngine keeps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rise_serve.export.parity import PARITY_TOLERANCE
from rise_serve.model.batching import collate
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed, prepare_checked
from rise_serve.model.sparse.me_order import me_token_order


def dense_scene(seed: int, n: int = 40000) -> np.ndarray:
    """Points spread through the whole workspace: far more than 100 stride-32 cells."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-0.48, -0.48, 0.02], [0.48, 0.48, 0.98], (n, 3))
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 3))], axis=1).astype(np.float32)


@pytest.fixture(scope="module")
def crowded():
    return [prepare_checked(dense_scene(s), ProcessingConfig()) for s in (0, 1)]


def test_kept_cells_are_the_first_in_me_row_order(golden_policy, crowded):
    cloud = crowded[0]
    with torch.inference_mode():
        tokens = golden_policy.sparse_encoder(collate([cloud]), 1, [cloud.coords])
        lexicographic = golden_policy.sparse_encoder(collate([cloud]), 1)
    assert int(tokens.num_cells[0]) > 100 and int(tokens.num_tokens[0]) == 100
    batch0 = np.concatenate([np.zeros((len(cloud), 1), np.int32), cloud.coords], 1)
    official = {tuple(c) for c in me_token_order(batch0)[:100, 1:].tolist()}
    encoding = golden_policy.sparse_encoder.position_embedding
    expected = encoding(torch.tensor(sorted(official)))
    got = tokens.pos[0]
    assert sorted(map(lambda r: r.tobytes(), got.numpy())) == sorted(map(lambda r: r.tobytes(), expected.numpy()))
    # the test can fail: the lexicographic choice is a different set
    assert not torch.equal(lexicographic.pos[0].sort(0).values, got.sort(0).values)


def test_crowded_samples_are_batch_invariant(golden_policy, crowded, golden):
    from rise_serve.model.preprocess import Cloud

    pipeline = EagerPipeline(golden_policy, ProcessingConfig())
    small = Cloud(feats=golden["cloud"], coords=golden["coords"])
    clouds = [crowded[0], small, crowded[1]]
    noise = np.stack([noise_from_seed(s, 20, 10) for s in range(3)])
    batched = pipeline.run(clouds, noise).chunks
    assert [c.num_tokens for c in batched] == [100, 33, 100]
    for i, cloud in enumerate(clouds):
        single = pipeline.run([cloud], noise[i : i + 1]).chunks[0]
        # Batch size changes the GEMMs' summation order and so the rounding, by CPU: worst 2.0e-5 on an
        # AVX2 EPYC, so the bound is the parity bound the product promises for any change of kernels.
        np.testing.assert_allclose(
            batched[i].actions_normalized, single.actions_normalized, atol=PARITY_TOLERANCE, rtol=0
        )
