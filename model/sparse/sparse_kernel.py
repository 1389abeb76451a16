"""The compiled sparse kernels (`sparse_kernel.c`): kernel maps from a lookup grid, and a
few-channel convolution from its neighbour table.

Built by `pip install` where a C compiler is found; without it `available()` is False: the
coordinate sets build their maps with torch, and the `direct` strategy (conv.py) runs the
dense gather instead.

The convolutions run on an OpenMP team of torch.get_num_threads() threads, as torch's own
operators do (they name their team size too: OpenMP's default is per calling thread, and a
server's engine thread is not the one that set it). The shared object names libgomp.so.1, which
torch has already loaded (it is imported first, here): the dynamic loader reuses a loaded
library of that name, so the team comes from torch's own pool, whose workers, still spinning
from torch's last parallel operator, take the work at once. A second OpenMP runtime would put a
second set of threads on the same cores: that is what happens where a torch wheel ships its
libgomp under another name (some rename the libraries they bundle) and the system's is loaded
beside it; the results are the same, only the threads are not shared.
"""

from __future__ import annotations

import numpy as np
import torch

from ..native import COUNT, POINTER, NativeLibrary

__all__ = [
    "LANES",
    "NOT_BUILT",
    "PAIR_COLUMNS",
    "available",
    "coarse_cells",
    "first_occurrences",
    "gather_conv",
    "grid_pairs",
    "grid_table",
    "pair_conv",
    "sum_pool",
    "symmetric_pairs",
    "takes",
]

NOT_BUILT = (
    "the compiled sparse convolution (rise_serve.model.sparse._sparse_kernel) is not built: reinstall "
    "rise-serve where a C compiler is found (apt-get install gcc), e.g. pip install --force-reinstall --no-deps -e ."
)
LANES = 16  # gather_conv: C_out a multiple of this (one AVX-512 register of float32)
PAIR_COLUMNS = 64  # pair_conv: C_out a multiple of this (its tiles are 64 columns wide)


_LIBRARY = NativeLibrary(
    "rise_serve.model.sparse._sparse_kernel",
    {
        "rise_gather_conv": (POINTER, COUNT, COUNT, POINTER, COUNT, POINTER, COUNT, POINTER, COUNT, COUNT),
        "rise_pair_conv": (
            *(POINTER, COUNT, POINTER, POINTER, POINTER, POINTER, POINTER, COUNT),
            *(POINTER, COUNT, COUNT, POINTER, COUNT, COUNT, COUNT),
        ),
        "rise_grid_pairs": (POINTER, COUNT, POINTER, COUNT, POINTER, COUNT, COUNT, POINTER, POINTER, POINTER),
        "rise_symmetric_pairs": (POINTER, COUNT, POINTER, COUNT, POINTER, COUNT, POINTER, POINTER, POINTER),
        "rise_grid_table": (POINTER, COUNT, POINTER, COUNT, POINTER, COUNT, POINTER),
        "rise_first_occurrences": (POINTER, COUNT, POINTER, COUNT, POINTER),
        "rise_coarse_cells": (POINTER, COUNT, POINTER, COUNT, POINTER),
        "rise_sum_pool": (POINTER, POINTER, COUNT, COUNT, POINTER, COUNT, COUNT),
    },
    NOT_BUILT,
)


def _checked(status: int) -> int:
    if status == -4:
        raise IndexError("a kernel map or neighbour table names a row outside the features it indexes")
    if status == -3:
        raise MemoryError("the compiled sparse convolution ran out of memory")
    if status == -2:  # the callers' box check (`CoordinateSet._fits`) should have ruled it out
        raise IndexError("a kernel map query fell outside its coordinate set's lookup grid")
    if status < 0:
        raise ValueError(f"the compiled sparse kernel refused its arguments (status {status})")
    return status


def _int64(*tensors: torch.Tensor) -> list[torch.Tensor]:
    if any(t.dtype != torch.int64 or t.device.type != "cpu" for t in tensors):
        raise ValueError("the compiled sparse kernels take row indices as int64 CPU tensors")
    return [t.contiguous() for t in tensors]


def grid_pairs(
    grid: torch.Tensor, at: torch.Tensor, deltas: torch.Tensor, num_in: int
) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """(in_rows, out_rows, counts): for each offset j in order, the base rows i (ascending) whose
    cell at[i] + deltas[j] holds a grid row v < num_in, as pairs (v, i); counts[j] per offset."""
    grid, at, deltas = _int64(grid, at, deltas)
    in_rows, out_rows = (at.new_empty(len(deltas) * len(at)) for _ in range(2))
    counts = at.new_empty(len(deltas))
    total = _checked(
        _LIBRARY.loaded().rise_grid_pairs(
            *(grid.data_ptr(), len(grid), at.data_ptr(), len(at), deltas.data_ptr(), len(deltas), num_in),
            *(in_rows.data_ptr(), out_rows.data_ptr(), counts.data_ptr()),
        )
    )
    return in_rows[:total], out_rows[:total], counts.tolist()


def symmetric_pairs(
    grid: torch.Tensor, at: torch.Tensor, upper_deltas: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """The stride-1 map of a set onto itself from the offsets above the centre: (in_rows, out_rows,
    counts of the upper blocks), laid out as `kernel_map.symmetric_pairs` lays them out."""
    grid, at, upper_deltas = _int64(grid, at, upper_deltas)
    capacity = (2 * len(upper_deltas) + 1) * len(at)
    in_rows, out_rows = (at.new_empty(capacity) for _ in range(2))
    counts = at.new_empty(len(upper_deltas))
    total = _checked(
        _LIBRARY.loaded().rise_symmetric_pairs(
            *(grid.data_ptr(), len(grid), at.data_ptr(), len(at), upper_deltas.data_ptr(), len(upper_deltas)),
            *(in_rows.data_ptr(), out_rows.data_ptr(), counts.data_ptr()),
        )
    )
    return in_rows[:total], out_rows[:total], counts.tolist()


def first_occurrences(at: torch.Tensor, cells: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(grid, first): keep-first duplicate removal of rows in cells at[i] of a `cells`-cell grid.
    first: the row where each distinct cell first appears (ascending); grid: each cell's number
    among them, len(first) where empty."""
    return _numbered_cells("rise_first_occurrences", at, cells)


def coarse_cells(at: torch.Tensor, cells: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(grid, occupied): the cells at[i] of a `cells`-cell grid that hold a row, ascending, and the
    grid numbering them (len(occupied) where empty)."""
    return _numbered_cells("rise_coarse_cells", at, cells)


def _numbered_cells(function: str, at: torch.Tensor, cells: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A grid numbering some of the cells at[i] (their count where empty), and one int64 per cell numbered."""
    (at,) = _int64(at)
    grid, numbered = at.new_empty(cells), at.new_empty(len(at))
    run = getattr(_LIBRARY.loaded(), function)
    count = _checked(run(at.data_ptr(), len(at), grid.data_ptr(), cells, numbered.data_ptr()))
    return grid, numbered[:count]


def sum_pool(feats: torch.Tensor, target: torch.Tensor, num_out: int) -> torch.Tensor:
    """zeros(num_out, C).index_add_(0, target, feats), the same sums in the same order; C a multiple
    of LANES, float32 on the CPU (`takes`)."""
    (target,) = _int64(target)
    feats = feats.contiguous()
    if len(target) != len(feats) or feats.shape[1] % LANES:
        raise ValueError(f"sum pooling takes one target per row and a multiple of {LANES} channels")
    out = feats.new_empty(num_out, feats.shape[1])
    _checked(
        _LIBRARY.loaded().rise_sum_pool(
            feats.data_ptr(),
            target.data_ptr(),
            len(feats),
            feats.shape[1],
            out.data_ptr(),
            num_out,
            torch.get_num_threads(),
        )
    )
    return out


def grid_table(grid: torch.Tensor, at: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """rows[i, j] = grid[at[i] + deltas[j]]: the output-major lookup a dense gather reads."""
    grid, at, deltas = _int64(grid, at, deltas)
    rows = at.new_empty(len(at), len(deltas))
    _checked(
        _LIBRARY.loaded().rise_grid_table(
            grid.data_ptr(), len(grid), at.data_ptr(), len(at), deltas.data_ptr(), len(deltas), rows.data_ptr()
        )
    )
    return rows


def available() -> bool:
    """Whether the compiled sparse kernels were built with this installation."""
    return _LIBRARY.library is not None


def takes(feats: torch.Tensor, kernel: torch.Tensor | None = None, columns: int = LANES) -> bool:
    """Whether the compiled kernels run this operation: built, CPU float32 inference, its output
    width (kernel's C_out, or feats' own for `sum_pool`) a multiple of `columns` (LANES, or
    PAIR_COLUMNS for `pair_conv`)."""
    weights = feats if kernel is None else kernel
    return (
        available()
        and feats.device.type == "cpu"
        and feats.dtype == weights.dtype == torch.float32
        and weights.shape[-1] % columns == 0
        and not (torch.is_grad_enabled() and (feats.requires_grad or weights.requires_grad))
    )


def gather_conv(feats: torch.Tensor, neighbours: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """out[u] = sum_j feats[neighbours[u, j]] @ kernel[j] over the neighbours present (< len(feats)).

    feats [N_in, C_in] float32; neighbours [N_out, K] int64 with len(feats) where absent, as a
    `NeighbourTable` holds them; kernel [K, C_in, C_out]. No gradient: `takes` says when it applies.
    """
    lib = _LIBRARY.loaded()
    (neighbours,) = _int64(neighbours)
    num_out, volume = neighbours.shape
    if kernel.shape[:2] != (volume, feats.shape[1]):
        raise ValueError(f"kernel {tuple(kernel.shape)} must be [K={volume}, C_in={feats.shape[1]}, C_out]")
    feats, kernel = feats.contiguous(), kernel.contiguous()
    out = feats.new_empty(num_out, kernel.shape[2])
    status = lib.rise_gather_conv(
        feats.data_ptr(),
        feats.shape[0],
        feats.shape[1],
        neighbours.data_ptr(),
        volume,
        kernel.data_ptr(),
        kernel.shape[2],
        out.data_ptr(),
        num_out,
        torch.get_num_threads(),
    )
    _checked(status)
    return out


def pair_conv(
    feats: torch.Tensor,
    in_rows: torch.Tensor,
    out_rows: torch.Tensor,
    blocks: list[tuple[int, slice]],
    order: list[int],
    kernel: torch.Tensor,
    num_out: int,
) -> torch.Tensor:
    """out[u] = sum over the pairs (v, u): feats[v] @ kernel[offset of the pair's block], the blocks
    (kernel offset, slice of the pair lists, as `KernelMap.blocks()`) summed in `order`.

    feats [N_in, C_in] float32, kernel [K, C_in, C_out] with C_out a multiple of PAIR_COLUMNS;
    each output row at most once per block (as in every `KernelMap`). No gradient.
    """
    lib = _LIBRARY.loaded()
    volume, c_in, c_out = kernel.shape
    if feats.shape[1] != c_in or c_out % PAIR_COLUMNS:
        raise ValueError(f"kernel {tuple(kernel.shape)} must be [K, C_in={feats.shape[1]}, C_out % 64 == 0]")
    in_rows, out_rows = _int64(in_rows, out_rows)
    feats, kernel = feats.contiguous(), kernel.contiguous()
    # the block tables as numpy arrays: a few microseconds less each than torch tensors, ~12 calls a frame
    starts = np.array([rows.start for _, rows in blocks] + [blocks[-1][1].stop if blocks else 0], dtype=np.int64)
    offsets = np.array([offset for offset, _ in blocks], dtype=np.int64)
    sequence = np.array(order, dtype=np.int64)
    if sorted(order) != list(range(len(blocks))) or starts[-1] > min(len(in_rows), len(out_rows)):
        raise ValueError("the block order must list every block once, and the blocks must lie in the pair lists")
    out = feats.new_empty(num_out, c_out)
    _checked(
        lib.rise_pair_conv(
            *(feats.data_ptr(), c_in, in_rows.data_ptr(), out_rows.data_ptr()),
            *(starts.ctypes.data, offsets.ctypes.data, sequence.ctypes.data, len(blocks)),
            *(kernel.data_ptr(), volume, c_out, out.data_ptr(), len(feats), num_out, torch.get_num_threads()),
        )
    )
    return out
