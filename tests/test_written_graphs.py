"""The ONNX graphs rise-export writes directly, against the torch modules they replace.

Small random models in shapes other than RISE's (other widths, kernel size, groups, horizon,
heads, layer counts) check that the rewrites are general: torch's own Conv1d, ConvTranspose1d,
GroupNorm, Mish and attention give the expected values.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from rise_serve.export.sampler_graph import sampler_graph
from rise_serve.export.transformer_graph import is_writable, transformer_graph
from rise_serve.model.ddim import DDIMSchedule
from rise_serve.model.diffusion import DDIMSampler, FilmTableSampler
from rise_serve.model.transformer import Transformer
from rise_serve.model.unet import ConditionalUnet1D, residual_blocks


def session(model) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def randomise(module: torch.nn.Module, seed: int) -> None:
    """Random values everywhere, norm scales and shifts included (their defaults are 1 and 0)."""
    generator = torch.Generator().manual_seed(seed)

    def randn(shape: torch.Size) -> torch.Tensor:
        return torch.randn(shape, generator=generator)

    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, torch.nn.GroupNorm | torch.nn.LayerNorm):
                m.weight.copy_(1 + 0.3 * randn(m.weight.shape))
                m.bias.copy_(0.3 * randn(m.bias.shape))
                continue
            for p in m.parameters(recurse=False):
                fan_in = p[0].numel() if p.ndim > 1 else 10
                p.copy_(randn(p.shape) / fan_in**0.5)


@pytest.mark.parametrize(
    ("down_dims", "kernel", "groups", "horizon", "steps"),
    [((32, 64, 128), 3, 4, 16, 4), ((48, 96), 5, 8, 12, 3)],
)
def test_sampler_graph_matches_the_model_sampler(down_dims, kernel, groups, horizon, steps):
    torch.manual_seed(0)
    unet = ConditionalUnet1D(
        input_dim=7,
        global_cond_dim=24,
        diffusion_step_embed_dim=16,
        down_dims=down_dims,
        kernel_size=kernel,
        n_groups=groups,
    ).eval()
    randomise(unet, 1)
    schedule = DDIMSchedule.official(100, steps)
    readout, noise = torch.randn(3, 24), torch.randn(3, horizon, 7)
    with torch.no_grad():
        expected = DDIMSampler(unet, schedule)(readout, noise).numpy()
    model = sampler_graph(unet, schedule, horizon, opset=17)
    assert not {"Conv", "ConvTranspose"} & {n.op_type for n in model.graph.node}  # all MatMuls
    got = session(model).run(None, {"readout": readout.numpy(), "noise": noise.numpy()})[0]
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=2e-5, rtol=0)
    single = session(model).run(None, {"readout": readout[:1].numpy(), "noise": noise[:1].numpy()})[0]
    np.testing.assert_allclose(single, expected[:1], atol=2e-5, rtol=0)


@pytest.mark.parametrize(
    ("down_dims", "kernel", "groups", "horizon", "steps"), [((32, 64, 128), 3, 4, 16, 4), ((48, 96), 5, 8, 12, 3)]
)
def test_film_table_sampler_matches_the_model_sampler_without_per_step_conditioning(
    down_dims, kernel, groups, horizon, steps
):
    unet = ConditionalUnet1D(7, 24, 16, down_dims, kernel, groups).eval()
    randomise(unet, 2)
    schedule = DDIMSchedule.official(100, steps)
    readout, noise = torch.randn(3, 24), torch.randn(3, horizon, 7)
    with torch.no_grad():
        expected = DDIMSampler(unet, schedule)(readout, noise)
        sampler = FilmTableSampler(unet, schedule)
        calls = []  # the step MLP and every block's conditioning must stay out of the loop
        conditioning = [unet.diffusion_step_encoder] + [b.cond_encoder for b in residual_blocks(unet)]
        hooks = [m.register_forward_hook(lambda *_: calls.append(1)) for m in conditioning]
        got = sampler(readout, noise)
        for hook in hooks:
            hook.remove()
    assert calls == []
    assert len(sampler.widths) == len(residual_blocks(unet)) == 4 * len(down_dims)  # down, mid, up
    np.testing.assert_allclose(got.numpy(), expected.numpy(), atol=2e-5, rtol=0)
    with torch.no_grad():  # both inputs matter, so the agreement above is not that of a constant
        assert not torch.allclose(got, DDIMSampler(unet, schedule)(readout, torch.randn_like(noise)), atol=1e-3)
        assert not torch.allclose(got, sampler(torch.randn_like(readout), noise), atol=1e-3)  # the FiLM product


def test_sampler_graph_refuses_an_odd_horizon():
    unet = ConditionalUnet1D(input_dim=4, global_cond_dim=8, diffusion_step_embed_dim=8, down_dims=(16, 32))
    with pytest.raises(ValueError, match="even horizon"):
        sampler_graph(unet, DDIMSchedule.official(100, 2), 15, opset=17)


def test_transformer_graph_matches_the_model_with_padding():
    torch.manual_seed(0)
    transformer = Transformer(d_model=64, nhead=4, num_encoder_layers=2, num_decoder_layers=1, dim_feedforward=96)
    transformer.eval()
    randomise(transformer, 2)
    query = torch.randn(1, 64)
    tokens, pos = torch.randn(3, 11, 64), torch.randn(3, 11, 64)
    mask = torch.zeros(3, 11, dtype=torch.bool)
    mask[1, 7:] = True  # padding slots must not change the unpadded samples' readout
    mask[2, 2:] = True
    with torch.no_grad():
        expected = transformer(tokens, pos, mask, query).numpy()
    model = transformer_graph(transformer, query, opset=17)
    feed = {"tokens": tokens.numpy(), "pos": pos.numpy(), "padding_mask": mask.numpy()}
    got = session(model).run(None, feed)[0]
    np.testing.assert_allclose(got, expected, atol=2e-5, rtol=0)
    # the same sample alone, without its padding, gives the same readout
    alone = session(model).run(None, {k: v[2:3, :2] for k, v in feed.items()})[0]
    np.testing.assert_allclose(alone, expected[2:3], atol=2e-5, rtol=0)


def test_transformers_the_writer_does_not_cover_are_recognised():
    # rise-export traces these instead (the decoder rewrite needs a constant decoder input)
    two = Transformer(d_model=32, nhead=4, num_encoder_layers=1, num_decoder_layers=2, dim_feedforward=64)
    assert not is_writable(two)
    with pytest.raises(ValueError, match="one decoder layer"):
        transformer_graph(two, torch.randn(1, 32), opset=17)
    assert is_writable(Transformer(d_model=32, nhead=4, num_encoder_layers=1, num_decoder_layers=1))
