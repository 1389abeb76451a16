"""RISE's sparse point-cloud encoder: ResNet14 on sparse voxels, then tokens.

Module names mirror the official `policy/tokenizer.py` and `policy/minkowski/resnet.py`
so that `state_dict()` keys are identical (`sparse_encoder.cloud_encoder.layer1.0.conv1.kernel`, ...).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from .positional import SparsePositionalEncoding
from .sparse import SparseBatchNorm, SparseConv3d, SparsePool3d, SparseReLU, SparseTensor
from .sparse.me_order import me_token_order

log = logging.getLogger(__name__)


class BasicBlock(nn.Module):
    """Two k3 convs with batch norm; the residual branch is a 1x1 strided conv + BN."""

    def __init__(self, inplanes: int, planes: int, stride: int, bn_momentum: float = 0.1):
        super().__init__()
        self.conv1 = SparseConv3d(inplanes, planes, kernel_size=3, stride=stride)
        self.norm1 = SparseBatchNorm(planes, momentum=bn_momentum)
        self.conv2 = SparseConv3d(planes, planes, kernel_size=3, stride=1)
        self.norm2 = SparseBatchNorm(planes, momentum=bn_momentum)
        self.relu = SparseReLU(inplace=True)  # its inputs are batch-norm outputs nothing else reads
        self.downsample = nn.Sequential(
            SparseConv3d(inplanes, planes, kernel_size=1, stride=stride),
            SparseBatchNorm(planes, momentum=bn_momentum),
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        residual = self.downsample(x)
        return out.with_feats(torch.relu_(out.feats.add_(residual.feats)))


class ResNet14(nn.Module):
    """Stem conv + sum pool + four stride-2 BasicBlocks + a 1x1 conv with bias (overall stride 32)."""

    def __init__(self, in_channels: int, out_channels: int, init_dim: int, planes: tuple[int, int, int, int]):
        super().__init__()
        self.conv1 = SparseConv3d(in_channels, init_dim, kernel_size=3, stride=1)
        self.bn1 = SparseBatchNorm(init_dim, momentum=0.02)
        self.relu = SparseReLU(inplace=True)
        self.pool = SparsePool3d(kernel_size=2, stride=2, mode="sum")
        widths = (init_dim, *planes)
        self.layer1 = nn.Sequential(BasicBlock(widths[0], widths[1], stride=2))
        self.layer2 = nn.Sequential(BasicBlock(widths[1], widths[2], stride=2))
        self.layer3 = nn.Sequential(BasicBlock(widths[2], widths[3], stride=2))
        self.layer4 = nn.Sequential(BasicBlock(widths[3], widths[4], stride=2))
        self.final = SparseConv3d(widths[4], out_channels, kernel_size=1, stride=1, bias=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.pool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.final(x)


@dataclass(frozen=True)
class Tokens:
    """The encoder's output for a batch: padded tokens, their positional encodings and mask."""

    tokens: torch.Tensor  # [B, T, C]
    pos: torch.Tensor  # [B, T, C]
    padding_mask: torch.Tensor  # [B, T] bool, True = padding
    num_tokens: torch.Tensor  # [B] int64, unmasked tokens per sample
    num_cells: torch.Tensor  # [B] int64, encoder output cells per sample before truncation

    def trimmed(self) -> Tokens:
        """The same tokens padded only to the batch's longest sample instead of `max_num_token`.

        The transformer masks padded keys and nothing reads padded queries, so the readout is
        the same function; training uses it because simulated frames give 5-12 tokens of 100.
        """
        length = int(self.num_tokens.max())  # >= 1: `require_tokens` refuses samples without tokens
        return replace(
            self,
            tokens=self.tokens[:, :length],
            pos=self.pos[:, :length],
            padding_mask=self.padding_mask[:, :length],
        )


def require_tokens(tokens: Tokens) -> Tokens:
    """Refuse samples without tokens: attention over an all-masked key set returns NaN."""
    empty = (tokens.num_tokens == 0).nonzero().flatten().tolist()
    if empty:
        raise EmptyCloudError(f"samples {empty} have no points in the workspace")
    return tokens


class EmptyCloudError(ValueError):
    """No points survive the workspace crop, so there is nothing to condition on."""


class Sparse3DEncoder(nn.Module):
    """Cloud -> at most `max_num_token` tokens per sample, zero-padded, with a padding mask."""

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        max_num_token: int = 100,
        init_dim: int = 64,
        planes: tuple[int, int, int, int] = (64, 128, 256, 512),
    ):
        super().__init__()
        self.max_num_token = max_num_token
        self.cloud_encoder = ResNet14(input_dim, output_dim, init_dim, planes)
        self.position_embedding = SparsePositionalEncoding(output_dim)

    def forward(
        self, cloud: SparseTensor, batch_size: int, source_coords: Sequence[np.ndarray] | None = None
    ) -> Tokens:
        """Tokens for `batch_size` samples.

        source_coords: each sample's voxel coordinates [N_i, 3] as fed to the official network
        (before duplicate removal, official row order). A sample with more than `max_num_token`
        cells keeps the cells MinkowskiEngine would keep: the first ones in ME's hash-table row
        order, replayed by `sparse.me_order`. Without it, such a sample keeps the
        lexicographically first cells, which is not the official choice.
        """
        out = self.cloud_encoder(cloud)
        coords, feats = out.coords, out.feats
        batch = coords[:, 0]
        if out.manager.coordinates(out.stride).batch_bound > batch_size:
            raise ValueError(f"sparse tensor has batch indices beyond batch_size={batch_size}")
        # Counted by a scatter, not bincount, which on CUDA waits for the GPU to size its output.
        counts = torch.zeros(batch_size, dtype=torch.int64, device=batch.device).index_add_(
            0, batch, torch.ones_like(batch)
        )
        # Output rows are grouped by sample (lexicographic coordinate order), so a row's rank
        # inside its sample's slice is its default slot.
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(batch), device=batch.device) - starts[batch]
        cells = counts.tolist()  # the one read-back (a wait on CUDA) for every sample's count
        for b, n in enumerate(cells):
            if n <= self.max_num_token:
                continue
            if source_coords is None:
                log.warning(
                    "sample %d has %d cells > %d tokens and no source coordinates: keeping the "
                    "lexicographically first cells, not the official ones",
                    b,
                    n,
                    self.max_num_token,
                )
                continue
            start = sum(cells[:b])
            rows = slice(start, start + n)
            slot[rows] = _official_slots(coords[rows, 1:], source_coords[b], self.max_num_token)
        # One list of kept rows: each boolean-mask index would find them again (a wait on CUDA each).
        keep = ((slot >= 0) & (slot < self.max_num_token)).nonzero().squeeze(1)
        width = feats.shape[1]
        tokens = feats.new_zeros(batch_size, self.max_num_token, width)
        pos = feats.new_zeros(batch_size, self.max_num_token, width)
        at = (batch.index_select(0, keep), slot.index_select(0, keep))
        tokens[at] = feats.index_select(0, keep)
        pos[at] = self.position_embedding(coords.index_select(0, keep)[:, 1:])
        num_tokens = counts.clamp(max=self.max_num_token)
        padding_mask = torch.arange(self.max_num_token, device=batch.device).unsqueeze(0) >= num_tokens.unsqueeze(1)
        return Tokens(tokens=tokens, pos=pos, padding_mask=padding_mask, num_tokens=num_tokens, num_cells=counts)


def _official_slots(cells: torch.Tensor, source: np.ndarray, limit: int) -> torch.Tensor:
    """Slot of each stride-32 cell in ME's row order for this sample alone; -1 beyond `limit`."""
    source = np.asarray(source)
    with_batch = np.concatenate([np.zeros((len(source), 1), dtype=np.int32), source.astype(np.int32)], axis=1)
    official = me_token_order(with_batch)[:limit, 1:]
    rank = {tuple(c): i for i, c in enumerate(official.tolist())}
    return torch.tensor([rank.get(tuple(c), -1) for c in cells.tolist()], dtype=torch.int64, device=cells.device)
