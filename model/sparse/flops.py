"""Arithmetic of the sparse encoder: multiply-adds over the kernel-map pairs actually present.

A sparse convolution needs one C_in x C_out multiply-accumulate per (input, output, offset)
pair in its kernel map, so its floor is set by the pairs present, not by the 27 neighbours a
dense gather multiplies. `conv_work` runs a network once and records, for every
`SparseConv3d`, the pairs per kernel offset; benchmarks turn that into FLOPs and GEMM shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .layers import SparseConv3d
from .tensor import SparseTensor


def conv_flops(pairs: int, in_channels: int, out_channels: int) -> int:
    """FLOPs (multiply + add) of a sparse convolution with `pairs` kernel-map pairs present."""
    return 2 * pairs * in_channels * out_channels


@dataclass(frozen=True)
class ConvWork:
    """One sparse convolution's work on one input.

    pairs: pairs present per kernel offset that connects anything (a 1x1 stride-1 conv,
    a plain matmul, has one "offset" pairing every row with itself).
    """

    name: str
    in_channels: int
    out_channels: int
    kernel_size: int
    stride: int
    in_stride: int
    num_in: int
    num_out: int
    pairs: tuple[int, ...]
    offsets: tuple[int, ...]  # kernel index of each entry of `pairs`

    @property
    def num_pairs(self) -> int:
        return sum(self.pairs)

    @property
    def fill(self) -> float:
        """Fraction of the kernel's num_out x kernel_volume neighbour slots that are present."""
        return self.num_pairs / max(1, self.num_out * self.kernel_size**3)

    @property
    def flops(self) -> int:
        return conv_flops(self.num_pairs, self.in_channels, self.out_channels)

    @property
    def dense_flops(self) -> int:
        """What a gather over every offset with a pair (zeros for absent neighbours) multiplies."""
        return conv_flops(self.num_out * len(self.pairs), self.in_channels, self.out_channels)

    def gemm_shapes(self) -> list[tuple[int, int, int]]:
        """(M, K, N) of the matrix products the present pairs need: one per kernel offset."""
        return [(p, self.in_channels, self.out_channels) for p in self.pairs]


def conv_work(network: nn.Module, *inputs: object) -> list[ConvWork]:
    """Run `network(*inputs)` once (no grad) and record every SparseConv3d's pairs, in call order."""
    names = {module: name for name, module in network.named_modules()}
    records: list[ConvWork] = []

    def record(module: SparseConv3d, args: tuple[SparseTensor], _out: SparseTensor) -> None:
        x = args[0]
        if module.is_matmul:
            pairs: tuple[int, ...] = (len(x.feats),)
            offsets: tuple[int, ...] = (0,)
            num_out = len(x.feats)
        else:
            kmap = x.manager.kernel_map(x.stride, x.stride * module.stride, module.kernel_size)
            pairs, offsets, num_out = kmap.counts, kmap.offsets, kmap.num_out
        records.append(
            ConvWork(
                name=names.get(module, type(module).__name__),
                in_channels=module.in_channels,
                out_channels=module.out_channels,
                kernel_size=module.kernel_size,
                stride=module.stride,
                in_stride=x.stride,
                num_in=len(x.feats),
                num_out=num_out,
                pairs=tuple(pairs),
                offsets=tuple(offsets),
            )
        )

    handles = [m.register_forward_hook(record) for m in network.modules() if isinstance(m, SparseConv3d)]
    try:
        with torch.inference_mode():
            network(*inputs)
    finally:
        for handle in handles:
            handle.remove()
    return records


def total_flops(work: list[ConvWork]) -> int:
    return sum(w.flops for w in work)
