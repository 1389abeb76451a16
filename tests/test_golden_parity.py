"""End-to-end parity with the official RISE implementation on one real frame (official-golden).

Each stage is compared with the tolerances the golden README suggests, so a failure points
at the stage that departs.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rise_serve.model.batching import collate
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed
from rise_serve.model.postprocess import unnormalize_actions
from rise_serve.model.preprocess import Cloud, prepare_frame
from rise_serve.protocol.recordings.reader import RecordedFrames


@pytest.fixture(scope="module")
def frame(frames_dir):
    return RecordedFrames(frames_dir).frame(0)


@pytest.fixture(scope="module")
def golden_cloud(golden) -> Cloud:
    return Cloud(feats=golden["cloud"], coords=golden["coords"])


def test_preprocessing_is_bit_exact_in_official_row_order(frame, golden):
    cloud = prepare_frame(frame, ProcessingConfig())
    assert len(cloud) == int(golden["num_points_cloud"])
    assert np.array_equal(cloud.feats, golden["cloud"])
    assert np.array_equal(cloud.coords, golden["coords"])


def test_duplicate_voxels_keep_first_occurrence(golden_cloud, golden):
    st = collate([golden_cloud])
    assert np.array_equal(st.coords.numpy(), golden["sparse_C"])
    assert np.array_equal(st.feats.numpy(), golden["cloud"][golden["sparse_rows"]])


def test_encoder_tokens_and_positions(golden_policy, golden_cloud, golden):
    with torch.inference_mode():
        st = collate([golden_cloud])
        out = golden_policy.sparse_encoder.cloud_encoder(st)
        tokens = golden_policy.sparse_encoder(collate([golden_cloud]), 1)
    assert out.stride == int(golden["encoder_tensor_stride"][0])
    ours = {tuple(c): i for i, c in enumerate(out.coords.tolist())}
    assert set(ours) == {tuple(c) for c in golden["encoder_C"].tolist()}
    perm = [ours[tuple(c)] for c in golden["encoder_C"].tolist()]
    np.testing.assert_allclose(out.feats.numpy()[perm], golden["encoder_F"], atol=1e-6, rtol=0)

    n = int(golden["num_tokens"])
    assert int(tokens.num_tokens[0]) == n
    assert np.array_equal(tokens.padding_mask.numpy(), golden["padding_mask"])
    # token slots follow encoder row order, which is hash order in ME: match slots by position encoding
    golden_slot = {golden["pos"][0, i].tobytes(): i for i in range(n)}
    mapping = [golden_slot[tokens.pos[0, i].numpy().tobytes()] for i in range(n)]
    assert sorted(mapping) == list(range(n)), "positional encodings must match bit for bit"
    np.testing.assert_allclose(tokens.tokens[0, :n].numpy(), golden["tokens"][0, mapping], atol=1e-6, rtol=0)
    assert not tokens.tokens[0, n:].any() and not tokens.pos[0, n:].any()


def test_transformer_readout(golden_policy, golden):
    with torch.inference_mode():
        readout = golden_policy.transformer(
            torch.from_numpy(golden["tokens"]),
            torch.from_numpy(golden["pos"]),
            torch.from_numpy(golden["padding_mask"]),
            golden_policy.readout_embed.weight,
        )
    np.testing.assert_allclose(readout.numpy(), golden["readout"], atol=1e-5, rtol=0)


def test_every_unet_step(golden_policy, golden):
    assert golden_policy.action_decoder.schedule.timesteps == tuple(golden["unet_timesteps"].tolist())
    readout = torch.from_numpy(golden["readout"])
    with torch.inference_mode():
        for i, t in enumerate(golden["unet_timesteps"].tolist()):
            eps = golden_policy.action_decoder.model(
                torch.from_numpy(golden["unet_sample_in"][i]), torch.tensor([t]), readout
            )
            np.testing.assert_allclose(eps.numpy(), golden["unet_eps_out"][i], atol=1e-4, rtol=0)


def test_sampler_from_golden_readout(golden_policy, golden):
    with torch.inference_mode():
        actions = golden_policy.action_decoder.predict_action(
            torch.from_numpy(golden["readout"]), torch.from_numpy(golden["noise"])
        )
    # 20 DDIM steps amplify float rounding, which depends on the CPU's kernels: 1.8e-5 worst on an
    # AVX2 EPYC, under 1e-5 on AVX-512 Xeons; 1e-4 is the parity bound the product promises.
    np.testing.assert_allclose(actions.numpy(), golden["actions_normalized"], atol=1e-4, rtol=0)


def test_end_to_end_from_rgbd(golden_policy, frame, golden):
    pipeline = EagerPipeline(golden_policy, ProcessingConfig())
    out = pipeline.run([pipeline.prepare(frame)], golden["noise"])
    chunk = out.chunks[0]
    np.testing.assert_allclose(chunk.actions_normalized, golden["actions_normalized"][0], atol=1e-4, rtol=0)
    np.testing.assert_allclose(chunk.actions, golden["actions_camera"], atol=1e-4, rtol=0)
    assert chunk.num_tokens == int(golden["num_tokens"])


def test_unnormalisation_arithmetic_is_official(golden):
    actions = unnormalize_actions(golden["actions_normalized"][0], ProcessingConfig())
    assert np.array_equal(actions, golden["actions_camera"])


def test_seeded_noise_is_numpy_default_rng(golden):
    # The golden README: noise seed 1000, drawn with numpy's default generator.
    assert np.array_equal(noise_from_seed(int(golden["noise_seed"]), 20, 10), golden["noise"][0])
