"""The unrolled DDIM sampler written directly as an ONNX graph, shaped for ONNX Runtime's CPU kernels.

(readout [B, C], noise [B, T, A]) -> normalised actions [B, T, A]; the same arithmetic as
`DDIMSampler` over the model's `ConditionalUnet1D`, in a different order and layout:

- Activations are channels-last, [B, T, C]. Every Conv1d is one MatMul of the gathered input
  windows ([B, T, k*Cin], an im2col that is one Pad and one Gather) with the reshaped weight,
  so all B*T rows share one pass over the weight. ONNX Runtime's Conv runs 1-D kernels at
  about half its MatMul rate at these sizes, and once per batch item.
- The up-sampling ConvTranspose1d(k=4, stride 2) is written as its two output phases: one
  MatMul over 3-tap windows whose [even | odd] output halves interleave by a Reshape.
- GroupNorm is one InstanceNormalization over a [B, G, T, C/G] view, then the affine part.
- Each residual block's FiLM conditioning is Linear(Mish(cat(step_embedding(t), readout))).
  Mish is elementwise and the Linear splits over the concatenation, so the timestep's part is
  a table computed at export and the readout's part is one MatMul per request, instead of
  the step MLP and ten conditioning matmuls in each of the 20 steps.
- Mish is x * n / (n + 2), n = e^x (e^x + 2), which equals x * tanh(softplus(x)) and uses
  ONNX Runtime's vectorised Exp (its Softplus and Mish kernels are scalar, ~7x slower).

Only rounding changes; the export's parity check bounds the difference against eager.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import torch
from torch import nn

from ..model.ddim import DDIMSchedule
from ..model.unet import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock, film_split, residual_blocks
from .onnx_builder import GraphBuilder

# Above this Mish(x) = x in float32; clipping the exponent keeps e^x (e^x + 2) finite.
_MISH_CLIP = 20.0


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32)


@dataclass(frozen=True)
class _Linear:
    """x [B, T, in] -> [B, T_out, out]: a 1-D convolution as a MatMul over gathered windows."""

    weight: str  # [taps * in, out]
    bias: str
    taps: str | None  # int64 [T_out, taps]: rows of the zero-padded input per output row
    pad: int
    width: int  # taps * in
    out_len: int
    out_channels: int


@dataclass(frozen=True)
class _Norm:
    groups: int
    channels: int
    eps: float
    gamma: str
    beta: str


class _Writer:
    """Registers the U-Net's weights once and writes nodes for any number of steps."""

    def __init__(self, g: GraphBuilder, unet: ConditionalUnet1D, schedule: DDIMSchedule, horizon: int):
        self.g, self.unet, self.schedule = g, unet, schedule
        self.blocks = residual_blocks(unet)
        length = horizon
        self.down = []
        for resnet, resnet2, downsample in unet.down_modules:
            first, second = self._residual(resnet, length), self._residual(resnet2, length)
            sample = None if isinstance(downsample, nn.Identity) else self._conv(downsample.conv, length)
            self.down.append((first, second, sample))
            length = sample.out_len if sample else length
        self.mid = [self._residual(m, length) for m in unet.mid_modules]
        self.up = []
        for resnet, resnet2, upsample in unet.up_modules:
            first, second = self._residual(resnet, length), self._residual(resnet2, length)
            sample = None if isinstance(upsample, nn.Identity) else self._upsample(upsample.conv, length)
            self.up.append((first, second, sample, length))
            length = 2 * length if sample else length
        head, last = unet.final_conv
        self.head = self._block(head, length)
        self.last = self._conv(last, length)
        if length != horizon:
            raise ValueError(f"the U-Net maps horizon {horizon} to {length}; use an even horizon")

    # ---- weights -------------------------------------------------------------------------

    def _conv(self, conv: nn.Conv1d, length: int) -> _Linear:
        (k,), (pad,), (stride,), (dilation,) = conv.kernel_size, conv.padding, conv.stride, conv.dilation
        if dilation != 1 or conv.groups != 1:
            raise ValueError("only plain Conv1d layers (no dilation or groups) can be exported")
        out_len = (length + 2 * pad - k) // stride + 1
        weight = _array(conv.weight).transpose(2, 1, 0).reshape(k * conv.in_channels, conv.out_channels)
        taps = None
        if k > 1 or pad or stride > 1:
            rows = np.arange(out_len)[:, None] * stride + np.arange(k)[None, :]
            taps = self.g.weight(rows.astype(np.int64), "taps")
        bias = self.g.weight(_array(conv.bias), "b")
        return _Linear(self.g.weight(weight), bias, taps, pad, k * conv.in_channels, out_len, conv.out_channels)

    def _upsample(self, conv: nn.ConvTranspose1d, length: int) -> _Linear:
        """ConvTranspose1d(C, C, 4, stride 2, padding 1): out[2j] = x[j] W1 + x[j-1] W3 and
        out[2j+1] = x[j+1] W0 + x[j] W2, i.e. [x[j-1], x[j], x[j+1]] times one [3C, 2C] matrix."""
        if (conv.kernel_size, conv.stride, conv.padding, conv.output_padding) != ((4,), (2,), (1,), (0,)):
            raise ValueError("only the U-Net's ConvTranspose1d(k=4, stride=2, padding=1) can be exported")
        w = _array(conv.weight)  # [Cin, Cout, 4]
        zero = np.zeros_like(w[:, :, 0])
        even = np.concatenate([w[:, :, 3], w[:, :, 1], zero])
        odd = np.concatenate([zero, w[:, :, 2], w[:, :, 0]])
        rows = np.arange(length)[:, None] + np.arange(3)[None, :]
        bias = _array(conv.bias)
        return _Linear(
            self.g.weight(np.concatenate([even, odd], 1)),
            self.g.weight(np.concatenate([bias, bias]), "b"),
            self.g.weight(rows.astype(np.int64), "taps"),
            1,
            3 * conv.in_channels,
            length,
            conv.out_channels,
        )

    def _norm(self, norm: nn.GroupNorm) -> _Norm:
        g = self.g
        return _Norm(
            norm.num_groups,
            norm.num_channels,
            norm.eps,
            g.weight(_array(norm.weight), "gamma"),
            g.weight(_array(norm.bias), "beta"),
        )

    def _block(self, block: Conv1dBlock, length: int) -> tuple[_Linear, _Norm]:
        conv, norm, _ = block.block
        return self._conv(conv, length), self._norm(norm)

    def _residual(self, block: ConditionalResidualBlock1D, length: int):
        residual = self._conv(block.residual_conv, length) if isinstance(block.residual_conv, nn.Conv1d) else None
        return self._block(block.blocks[0], length), self._block(block.blocks[1], length), residual

    # ---- nodes ---------------------------------------------------------------------------

    def linear(self, layer: _Linear, x: str) -> str:
        g = self.g
        if layer.taps is not None:
            x = g.op("Pad", x, g.const([0, layer.pad, 0, 0, layer.pad, 0], np.int64))
            x = g.op("Gather", x, layer.taps, axis=1)  # [B, T_out, taps, C]
            x = g.op("Reshape", x, g.const([-1, layer.out_len, layer.width], np.int64))
        return g.op("Add", g.op("MatMul", x, layer.weight), layer.bias)

    def group_norm(self, norm: _Norm, x: str, length: int) -> str:
        return self.g.op("Add", self.g.op("Mul", self.normalise(norm, x, length), norm.gamma), norm.beta)

    def normalise(self, norm: _Norm, x: str, length: int) -> str:
        """GroupNorm without its affine part: InstanceNormalization over a [B, G, T, C/G] view."""
        g, groups = self.g, norm.groups
        view = g.op("Reshape", x, g.const([-1, length, groups, norm.channels // groups], np.int64))
        view = g.op("Transpose", view, perm=[0, 2, 1, 3])
        ones, zeros = g.const(np.ones(groups)), g.const(np.zeros(groups))
        view = g.op("InstanceNormalization", view, ones, zeros, epsilon=norm.eps)
        view = g.op("Transpose", view, perm=[0, 2, 1, 3])
        return g.op("Reshape", view, g.const([-1, length, norm.channels], np.int64))

    def mish(self, x: str) -> str:
        g, two = self.g, self.g.const(2.0)
        e = g.op("Exp", g.op("Clip", x, "", g.const(_MISH_CLIP)))
        n = g.op("Mul", e, g.op("Add", e, two))
        return g.op("Mul", x, g.op("Div", n, g.op("Add", n, two)))

    def conv_block(self, block: tuple[_Linear, _Norm], x: str) -> str:
        conv, norm = block
        return self.mish(self.group_norm(norm, self.linear(conv, x), conv.out_len))

    def residual(self, block, x: str, scale: str, shift: str) -> str:
        first, second, residual = block
        out = self.g.op("Add", self.g.op("Mul", self.conv_block(first, x), scale), shift)
        out = self.conv_block(second, out)
        return self.g.op("Add", out, self.linear(residual, x) if residual else x)

    def predict_noise(self, x: str, films: list[str]) -> str:
        g, film = self.g, iter(zip(films[::2], films[1::2], strict=True))
        skips = []
        for first, second, sample in self.down:
            x = self.residual(second, self.residual(first, x, *next(film)), *next(film))
            skips.append(x)
            x = self.linear(sample, x) if sample else x
        for block in self.mid:
            x = self.residual(block, x, *next(film))
        for first, second, sample, length in self.up:
            x = g.op("Concat", x, skips.pop(), axis=2)
            x = self.residual(second, self.residual(first, x, *next(film)), *next(film))
            if sample:  # [B, T, even | odd] -> [B, 2T, C]
                interleave = g.const([-1, 2 * length, sample.out_channels], np.int64)
                x = g.op("Reshape", self.linear(sample, x), interleave)
        return self.linear(self.last, self.conv_block(self.head, x))

    def ddim_step(self, index: int, sample: str, eps: str) -> str:
        """`DDIMSchedule.step` with the same float32 operations (x * 1 and + 0 * eps left out)."""
        g, s = self.g, self.schedule
        x0 = g.op("Sub", sample, g.op("Mul", eps, g.const(s.sqrt_one_minus_alpha[index].item())))
        x0 = g.op("Div", x0, g.const(s.sqrt_alpha[index].item()))
        x0 = g.op("Clip", x0, g.const(-s.clip_sample), g.const(s.clip_sample))
        keep, noise = s.sqrt_alpha_prev[index].item(), s.sqrt_one_minus_alpha_prev[index].item()
        out = x0 if keep == 1.0 else g.op("Mul", x0, g.const(keep))
        return out if noise == 0.0 else g.op("Add", out, g.op("Mul", eps, g.const(noise)))

    def films(self, readout: str) -> list[str]:
        """Every block's FiLM (scale, shift) for every step: [B, 1, C] each, step-major."""
        g = self.g
        split = film_split(self.unet, self.schedule.timesteps)
        per_request = g.op("MatMul", self.mish(readout), g.weight(_array(split.readout_weight)))  # [B, F]
        per_request = g.op("Unsqueeze", per_request, g.const([1], np.int64))  # [B, 1, F]
        width = split.table.shape[1]
        table = _array(split.table).reshape(1, len(self.schedule), width)
        films = g.op("Add", per_request, g.weight(table))  # [B, S, F]
        films = g.op("Reshape", films, g.const([0, 1, len(self.schedule) * width], np.int64))
        sizes = [size for both in split.widths for size in (both // 2,) * 2] * len(self.schedule)
        return g.op_n("Split", [films, g.const(sizes, np.int64)], len(sizes), axis=2)


def sampler_graph(unet: ConditionalUnet1D, schedule: DDIMSchedule, horizon: int, opset: int) -> onnx.ModelProto:
    """The whole sampler as one ONNX model with inputs `readout`, `noise` and output `actions`."""
    g = GraphBuilder("rise_ddim_sampler")
    readout = g.input("readout", np.float32, ["batch", _cond_width(unet)])
    action_dim = unet.final_conv[1].out_channels
    sample = g.input("noise", np.float32, ["batch", horizon, action_dim])
    writer = _Writer(g, unet, schedule, horizon)
    films = writer.films(readout)
    per_step = 2 * len(writer.blocks)  # a scale and a shift per residual block
    for index in range(len(schedule)):
        eps = writer.predict_noise(sample, films[index * per_step : (index + 1) * per_step])
        sample = writer.ddim_step(index, sample, eps)
    g.output(sample, "actions", np.float32, ["batch", horizon, action_dim])
    return g.model(opset, doc=__doc__ or "")


def _cond_width(unet: ConditionalUnet1D) -> int:
    step_dim = unet.diffusion_step_encoder[1].in_features
    return unet.mid_modules[0].cond_encoder[1].in_features - step_dim
