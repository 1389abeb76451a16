"""How a sparse convolution does its multiply-adds over a kernel map: named strategies.

    dense  gather every output's neighbours (zeros where absent) into one [N_out, K*C_in]
           matrix, then one matrix multiply. Simple and deterministic everywhere; it multiplies
           the zeros of missing neighbours too (the maps of real clouds are 26-49 % full).
    pairs  gather-GEMM-scatter per kernel offset (MinkowskiEngine / spconv style): only the
           pairs present are multiplied. The scatter is `index_add_`, which is deterministic
           on the CPU but uses atomics on CUDA, so it is the CPU default only. On the CPU, for
           inference, the compiled kernel fuses the three (sparse_kernel.c): each tile of six
           pairs by 64 output columns stays in registers while the weights stream once.
    direct the compiled kernel (sparse_kernel.c): each output row sums its present neighbours'
           products in registers, from the same table as dense, without the gathered matrix and
           without multiplying zeros. CPU float32 inference only; elsewhere it runs dense.
    auto   on the CPU: direct for convolutions with < 32 input channels (the 6-channel stem)
           where it is built (dense where not), pairs for the others; dense on CUDA.

All give the same sums (dense and direct in the same order; pairs in another, float32
rounding apart).
"""

from __future__ import annotations

import torch

from . import sparse_kernel
from .kernel_map import KernelMap, NeighbourTable
from .tensor import SparseTensor


def dense_conv(feats: torch.Tensor, table: NeighbourTable, kernel: torch.Tensor) -> torch.Tensor:
    """feats [N_in, C_in], kernel [K, C_in, C_out] -> [N_out, C_out] through one gather."""
    if not table.offsets:
        return feats.new_zeros(table.num_out, kernel.shape[-1])
    padded = torch.cat((feats, feats.new_zeros(1, feats.shape[1])))
    gathered = padded.index_select(0, table.neighbours.reshape(-1)).reshape(table.num_out, -1)
    return gathered @ _table_weights(table, kernel).reshape(-1, kernel.shape[-1])


def direct_conv(feats: torch.Tensor, table: NeighbourTable, kernel: torch.Tensor) -> torch.Tensor:
    """dense_conv's result through the compiled kernel where it applies, dense_conv's own elsewhere."""
    if not table.offsets or not sparse_kernel.takes(feats, kernel):
        return dense_conv(feats, table, kernel)
    return sparse_kernel.gather_conv(feats, table.neighbours, _table_weights(table, kernel))


def _table_weights(table: NeighbourTable, kernel: torch.Tensor) -> torch.Tensor:
    """The kernel's weights for the table's offsets, in its column order."""
    return kernel if table.offsets == tuple(range(len(kernel))) else kernel[list(table.offsets)]


def pair_conv(feats: torch.Tensor, kmap: KernelMap, kernel: torch.Tensor) -> torch.Tensor:
    """Per kernel offset: gather its input rows, multiply by its weights, add into its outputs.

    Through the compiled kernel where it applies (CPU float32 inference, C_out a multiple of 64):
    the same products added into each output in the same block order, without the gathered rows
    and the products written out in between (each product's dot over the input channels runs in
    channel order; MKL's may split it, so the two agree to float32 rounding); in torch otherwise."""
    if kmap.num_pairs and sparse_kernel.takes(feats, kernel, sparse_kernel.PAIR_COLUMNS):
        blocks = kmap.blocks()
        order = list(range(len(blocks)))
        if kmap.identity_block is not None:  # torch's path starts from the centre's plain matmul
            order.insert(0, order.pop(kmap.identity_block))
        return sparse_kernel.pair_conv(feats, kmap.in_rows, kmap.out_rows, blocks, order, kernel, kmap.num_out)
    blocks = kmap.blocks()
    if kmap.identity_block is not None:  # the last block: every row reads itself, one plain matmul
        out = feats @ kernel[blocks.pop()[0]]
    else:
        out = feats.new_zeros(kmap.num_out, kernel.shape[-1])
    if not blocks:
        return out
    scattered = blocks[-1][1].stop  # the pairs that need a gather and a scatter come first
    gathered = feats.index_select(0, kmap.in_rows[:scattered])
    if torch.is_grad_enabled() and (feats.requires_grad or kernel.requires_grad):
        # out= products are not differentiable: concatenate them instead, and still scatter once
        # (one index_add per offset would copy the whole output once per offset)
        products = torch.cat([gathered[rows] @ kernel[offset] for offset, rows in blocks])
        return out.index_add(0, kmap.out_rows[:scattered], products)
    # Inference: every product into one preallocated slab, then a single scatter-add; the sums
    # per output still run in block order, as above.
    products = feats.new_empty(scattered, kernel.shape[-1])
    for offset, rows in blocks:
        torch.mm(gathered[rows], kernel[offset], out=products[rows])
    return out.index_add_(0, kmap.out_rows[:scattered], products)


STRATEGIES = ("auto", "dense", "direct", "pairs")
# Below this many input channels the per-offset scatter of C_out-wide rows costs more than
# the dense gather's extra multiply-adds (the 6-channel stem: measured in bench/encoder_speed.py),
# and a row's sums fit in registers while its few inputs stream: the compiled kernel's case.
# At 64 channels and more the pair tiles win (64->64 at stride 1 on the golden frame, maps cached,
# scratch: torch's pairs 1.0 ms against direct's 1.5 in one run, compiled pairs 0.32 against
# torch's 1.45 in another).
PAIRS_MIN_IN_CHANNELS = 32


def sparse_conv(
    strategy: str, x: SparseTensor, out_stride: int, kernel_size: int, kernel: torch.Tensor
) -> torch.Tensor:
    """Features of the convolution of `x` at `out_stride`, computed with the named strategy."""
    if strategy == "auto":
        if x.feats.device.type != "cpu":
            strategy = "dense"
        else:
            strategy = "pairs" if kernel.shape[1] >= PAIRS_MIN_IN_CHANNELS else "direct"
    if strategy == "pairs":
        return pair_conv(x.feats, x.manager.kernel_map(x.stride, out_stride, kernel_size), kernel)
    if strategy in ("dense", "direct"):
        table = x.manager.neighbour_table(x.stride, out_stride, kernel_size)
        return (dense_conv if strategy == "dense" else direct_conv)(x.feats, table, kernel)
    raise ValueError(f"sparse convolution strategy must be one of {STRATEGIES}, got {strategy!r}")
