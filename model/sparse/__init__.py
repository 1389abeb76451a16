"""Sparse 3D convolution in plain PyTorch with MinkowskiEngine 0.5.4 semantics."""

from .coords import CoordinateManager, kernel_offsets
from .layers import SparseBatchNorm, SparseConv3d, SparsePool3d, SparseReLU, global_avg_pool
from .quantize import Quantization, average_duplicates, quantize
from .tensor import SparseTensor

__all__ = [
    "CoordinateManager",
    "Quantization",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparsePool3d",
    "SparseReLU",
    "SparseTensor",
    "average_duplicates",
    "global_avg_pool",
    "kernel_offsets",
    "quantize",
]
