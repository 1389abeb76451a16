"""Sparse layers with MinkowskiEngine's semantics and state_dict layout.

Parameter names and shapes match MinkowskiEngine 0.5.4 so that official checkpoints load:
`kernel` is [K, in, out] ([in, out] for a 1x1 stride-1 convolution), `bias` is [1, out],
and batch norm wraps a `torch.nn.BatchNorm1d` named `bn`.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import nn

from . import sparse_kernel
from .conv import sparse_conv
from .tensor import SparseTensor


class SparseConv3d(nn.Module):
    """MinkowskiConvolution (hypercube kernel, dilation 1, dimension 3).

    out[u] = sum_k in[u + offset_k * in_stride] @ kernel[k] over the input rows present.
    Stride 1 keeps the input coordinates; stride s outputs floor(c / (in_stride*s)) * that.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, bias: bool = False):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.strategy = "auto"  # see `conv.STRATEGIES`; not part of the state_dict
        volume = kernel_size**3
        self.is_matmul = volume == 1 and stride == 1
        shape = (in_channels, out_channels) if self.is_matmul else (volume, in_channels, out_channels)
        self.kernel = nn.Parameter(torch.empty(shape))
        self.bias = nn.Parameter(torch.empty(1, out_channels)) if bias else None
        bound = 1.0 / math.sqrt(in_channels * volume)  # MinkowskiEngine's default init
        nn.init.uniform_(self.kernel, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.is_matmul:
            out = x.feats @ self.kernel
            out_stride = x.stride
        else:
            out_stride = x.stride * self.stride
            out = sparse_conv(self.strategy, x, out_stride, self.kernel_size, self.kernel)
        if self.bias is not None:
            out = out + self.bias
        return x.with_feats(out, out_stride)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}"


class SparsePool3d(nn.Module):
    """MinkowskiSum/Avg/MaxPooling with a hypercube kernel.

    Avg divides by the number of input voxels present in the window, as ME does.
    """

    _REDUCE: ClassVar[dict[str, str]] = {"sum": "sum", "avg": "mean", "max": "amax"}

    def __init__(self, kernel_size: int, stride: int, mode: str = "sum"):
        super().__init__()
        if mode not in self._REDUCE:
            raise ValueError(f"pooling mode must be one of {sorted(self._REDUCE)}, got {mode!r}")
        self.kernel_size, self.stride, self.mode = kernel_size, stride, mode

    def forward(self, x: SparseTensor) -> SparseTensor:
        out_stride = x.stride * self.stride
        if self.kernel_size == self.stride and self.mode == "sum":
            # Each input voxel falls in exactly one window: a plain scatter-add.
            out_set, inverse = x.manager.strided(x.stride, out_stride)
            if sparse_kernel.takes(x.feats):  # the same sums in the same order, in C
                return x.with_feats(sparse_kernel.sum_pool(x.feats, inverse, len(out_set)), out_stride)
            out = x.feats.new_zeros(len(out_set), x.feats.shape[1]).index_add_(0, inverse, x.feats)
            return x.with_feats(out, out_stride)
        kmap = x.manager.kernel_map(x.stride, out_stride, self.kernel_size)
        index = kmap.out_rows.unsqueeze(1).expand(-1, x.feats.shape[1])
        out = x.feats.new_zeros(kmap.num_out, x.feats.shape[1])
        out = out.scatter_reduce(0, index, x.feats[kmap.in_rows], self._REDUCE[self.mode], include_self=False)
        return x.with_feats(out, out_stride)


class SparseBatchNorm(nn.Module):
    """MinkowskiBatchNorm: a BatchNorm1d over the feature rows."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(self.bn(x.feats))


class SparseReLU(nn.Module):
    """ReLU of the features; `inplace` overwrites the input's features (as nn.ReLU(inplace=True))."""

    def __init__(self, inplace: bool = False):
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(torch.relu_(x.feats) if self.inplace else torch.relu(x.feats))


def global_avg_pool(x: SparseTensor, batch_size: int) -> torch.Tensor:
    """MinkowskiGlobalAvgPooling: the mean feature row of each sample, [B, C]."""
    batch = x.coords[:, 0]
    total = x.feats.new_zeros(batch_size, x.feats.shape[1]).index_add_(0, batch, x.feats)
    count = torch.bincount(batch, minlength=batch_size).clamp_(min=1).to(x.feats.dtype)
    return total / count.unsqueeze(1)
