"""Kernel maps: which input row each output row reads through each kernel offset.

Two forms of the same map, each built straight from grid lookups:

* `KernelMap`, pair lists with one block per kernel offset that connects anything:
  `in_rows[i]` feeds `out_rows[i]` through offset `offsets[j]` for i in block j. The maps of
  a real cloud are 26-49 % full, so a convolution over the pairs does well under half the
  multiply-adds of a dense gather that pads missing neighbours with zeros.
* `NeighbourTable`, [N_out, K] input rows with `num_in` (a zero padding row) where absent:
  what a dense gather needs.

Everything here is plain torch on the coordinates' device, so it runs on CPU and CUDA.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class KernelMap:
    """Pairs (input row, output row) grouped by kernel offset.

    offsets: kernel indices of the blocks, in block order (offsets without pairs are left out).
    counts: pairs per block, as Python ints so that blocks are sliced without a device sync.
    identity_block: the block whose pairs are (r, r) for every row r (the centre offset of a
        stride-1 convolution), or None; a convolution can apply it as one plain matmul. It is
        always the last block.
    """

    in_rows: torch.Tensor  # [P] int64
    out_rows: torch.Tensor  # [P] int64
    offsets: tuple[int, ...]
    counts: tuple[int, ...]
    num_in: int
    num_out: int
    kernel_volume: int
    identity_block: int | None = None

    @property
    def num_pairs(self) -> int:
        return int(self.in_rows.shape[0])

    def blocks(self) -> list[tuple[int, slice]]:
        """(kernel index, slice of the pair lists) per block."""
        out, start = [], 0
        for offset, count in zip(self.offsets, self.counts, strict=True):
            out.append((offset, slice(start, start + count)))
            start += count
        return out

    def restricted_to(self, offset: int, kernel_volume: int) -> KernelMap:
        """The map of a smaller kernel that keeps only `offset` (e.g. a 1x1 strided conv from a 3x3x3 one)."""
        for j, (kernel_index, rows) in enumerate(self.blocks()):
            if kernel_index == offset:
                return KernelMap(
                    self.in_rows[rows],
                    self.out_rows[rows],
                    (0,),
                    (self.counts[j],),
                    self.num_in,
                    self.num_out,
                    kernel_volume,
                    0 if self.identity_block == j else None,
                )
        empty = self.in_rows[:0]
        return KernelMap(empty, empty, (), (), self.num_in, self.num_out, kernel_volume)


@dataclass(frozen=True)
class NeighbourTable:
    """neighbours[u, j] = input row at output u + offset `offsets[j]`, or `num_in` if absent."""

    neighbours: torch.Tensor  # [N_out, len(offsets)] int64
    offsets: tuple[int, ...]
    num_in: int

    @property
    def num_out(self) -> int:
        return int(self.neighbours.shape[0])


# Tables up to this many entries drop their empty offsets (coarse strides have some, and each
# costs a C_in x C_out block of the matrix multiply); larger ones are fine-stride maps, where
# every offset is present and the check alone would cost a pass over the table.
_PRUNE_MAX_ENTRIES = 1 << 16


def reads_back_free(device: torch.device) -> bool:
    """Whether reading a value back to Python costs nothing beyond the read: on the CPU; on CUDA it waits
    for every queued kernel (`bench/cuda_ops.py` counts such waits on the CPU by patching this)."""
    return device.type == "cpu"


def table_from_rows(rows: torch.Tensor, num_in: int) -> NeighbourTable:
    """Table from an output-major lookup rows[u, k] (`num_in` where absent), empty offsets dropped
    from small tables on the CPU (absent neighbours read the zero row, so keeping an empty offset is
    exact too). Off the CPU every offset is kept: finding the empty ones reads the table back, which
    waits for the device, and a small table's multiply costs a GPU less than that wait."""
    offsets = tuple(range(rows.shape[1]))
    if rows.numel() > _PRUNE_MAX_ENTRIES or not reads_back_free(rows.device):
        return NeighbourTable(rows, offsets, num_in)
    nearest = rows.amin(0).tolist() if len(rows) else [num_in] * rows.shape[1]
    kept = tuple(k for k in offsets if nearest[k] < num_in)
    return NeighbourTable(rows[:, list(kept)] if kept != offsets else rows, kept, num_in)


def pairs_from_rows(rows: torch.Tensor, offsets: list[int], num_in: int, kernel_volume: int) -> KernelMap:
    """Pairs from an offset-major lookup rows[j, u] = input row at output u + offset j (`num_in` if absent)."""
    num_out = int(rows.shape[1])
    flat = rows.reshape(-1)
    hit = (flat < num_in).nonzero().squeeze(1)  # ascending: block by block, outputs ascending inside
    # Block j holds the hits in [j * num_out, (j + 1) * num_out): find the edges by binary search
    # rather than dividing every hit (integer division is slow).
    starts = torch.arange(len(offsets) + 1, device=rows.device) * num_out
    edges = torch.searchsorted(hit, starts)
    counts_t = edges[1:] - edges[:-1]
    block_start = torch.repeat_interleave(starts[:-1], counts_t, output_size=len(hit))
    in_rows, out_rows = flat.index_select(0, hit), hit - block_start
    return map_from_blocks(in_rows, out_rows, offsets, counts_t.tolist(), num_in, num_out, kernel_volume)


def map_from_blocks(
    in_rows: torch.Tensor,
    out_rows: torch.Tensor,
    offsets: Sequence[int],
    counts: Sequence[int],
    num_in: int,
    num_out: int,
    kernel_volume: int,
    identity_block: int | None = None,
) -> KernelMap:
    """A map from pair lists laid out block by block, `counts[j]` pairs through `offsets[j]`;
    empty blocks are left out (identity_block indexes the blocks kept)."""
    kept = [j for j, c in enumerate(counts) if c]
    return KernelMap(
        in_rows=in_rows,
        out_rows=out_rows,
        offsets=tuple(offsets[j] for j in kept),
        counts=tuple(counts[j] for j in kept),
        num_in=num_in,
        num_out=num_out,
        kernel_volume=kernel_volume,
        identity_block=identity_block,
    )


def symmetric_map(
    in_rows: torch.Tensor, out_rows: torch.Tensor, upper: list[int], upper_counts: list[int], num_rows: int, volume: int
) -> KernelMap:
    """The map of pair lists in `symmetric_pairs`' layout: the blocks of the offsets above the
    centre (`upper`, `upper_counts` pairs each) mirrored in reverse, then those blocks, then the
    centre, which pairs every row with itself (the torch and the compiled builders both lay
    their pairs out so)."""
    offsets = [volume - 1 - k for k in reversed(upper)] + upper + [volume // 2]
    counts = [*reversed(upper_counts), *upper_counts, num_rows]
    identity = 2 * sum(1 for c in upper_counts if c)  # the centre, after the blocks kept
    return map_from_blocks(in_rows, out_rows, offsets, counts, num_rows, num_rows, volume, identity)


def symmetric_pairs(half_rows: torch.Tensor, half_offsets: list[int], num_rows: int, kernel_volume: int) -> KernelMap:
    """Stride-1 map of an odd kernel from the lookups of its positive half only.

    With the same coordinates in and out, u reads v through offset o exactly when v reads u
    through -o, so the negative half is the positive half with the pair lists swapped; the
    centre offset pairs every row with itself. Kernel index k and K-1-k are opposite offsets.
    half_rows[j, u]: the row at u + offset half_offsets[j] (all indices above the centre).
    """
    positive = pairs_from_rows(half_rows, half_offsets, num_rows, kernel_volume)
    ident = torch.arange(num_rows, device=half_rows.device)
    blocks = positive.blocks()
    # Negative offsets first, in ascending kernel index (the positive half read backwards),
    # then the positive half, then the centre last, so the pairs that need a gather and a
    # scatter are one contiguous range.
    in_parts = [positive.out_rows[rows] for _, rows in reversed(blocks)] + [positive.in_rows, ident]
    out_parts = [positive.in_rows[rows] for _, rows in reversed(blocks)] + [positive.out_rows, ident]
    upper, upper_counts = list(positive.offsets), list(positive.counts)
    return symmetric_map(torch.cat(in_parts), torch.cat(out_parts), upper, upper_counts, num_rows, kernel_volume)
