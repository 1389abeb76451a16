"""The `fast` preprocessing: torch on the inference device (CPU or CUDA).

It uses open3d's voxel grid (origin at the cloud's minimum minus half a voxel, float64
indices), so every voxel holds the same points as in the exact path. The voxels come out
sorted by voxel key instead of in open3d's hash-map order, which changes which duplicate
coordinate survives later and so moves the actions slightly (docs/model.md gives the
measured deviation). Order and values are deterministic on every device: for RGB-D frames
the per-voxel sums are sums of integers (depth in 2^-30 m, pixel index times that, colour
bytes), which float64 adds exactly in any order, CUDA atomics included; the voxel means
then equal the exact path's after the float32 cast.
"""

from __future__ import annotations

import numpy as np
import torch

from ..client.frames import RGBD
from .cloud import Cloud, check_point_array, finish_cloud
from .config import ProcessingConfig

_Z_UNITS = 2.0**30


class FastPreprocessor:
    name = "fast"

    def __init__(self, device: str | torch.device = "cpu"):
        self.device = torch.device(device)

    @torch.inference_mode()
    def frame(self, frame: RGBD, config: ProcessingConfig) -> Cloud:
        dev, k = self.device, frame.intrinsics
        units = torch.from_numpy(frame.depth.astype(np.int32)).to(dev).flatten()
        metres = (units.double() * frame.depth_scale).float()  # the official float32 depth
        pixel = torch.nonzero((metres > 0) & (metres.double() < config.depth_trunc)).squeeze(1)
        u = (pixel % frame.width).double()
        v = torch.div(pixel, frame.width, rounding_mode="floor").double()
        z = metres[pixel].double()
        voxel = _voxel_ids(torch.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z]), config.voxel_size)

        # Per voxel: sum(u z), sum(v z), sum(z), sum(r), sum(g), sum(b), count, with z as an
        # integer count of 2^-30 m (exact for the float32 depths above 8 mm) and colour bytes:
        # integers, so float64 sums them exactly in any order; the means follow from them.
        zq = torch.round(z * _Z_UNITS)
        rgb = torch.from_numpy(np.array(frame.color).reshape(-1, 3)).to(dev)[pixel].double()
        source = torch.cat([torch.stack([u * zq, v * zq, zq], dim=1), rgb, torch.ones_like(z)[:, None]], dim=1)
        sums = source.new_zeros(voxel.count, source.shape[1]).index_add_(0, voxel.ids, source)
        count = sums[:, 6:7]
        sums[:, :3] /= _Z_UNITS
        points = torch.stack(
            [(sums[:, 0] - k.cx * sums[:, 2]) / k.fx, (sums[:, 1] - k.cy * sums[:, 2]) / k.fy, sums[:, 2]], 1
        )
        return finish_cloud(_numpy(points / count), _numpy(sums[:, 3:6] / (255.0 * count)), config)

    @torch.inference_mode()
    def points(self, points: np.ndarray, config: ProcessingConfig) -> Cloud:
        check_point_array(points)
        rows = torch.from_numpy(np.asarray(points, dtype=np.float64)).to(self.device)
        voxel = _voxel_ids(rows[:, :3].T, config.voxel_size)
        # float64 sums; index_add_ adds in point order on the CPU (on CUDA the last bits
        # of a mean may depend on the atomics' order)
        source = torch.cat([rows, torch.ones_like(rows[:, :1])], dim=1)
        sums = source.new_zeros(voxel.count, 7).index_add_(0, voxel.ids, source)
        means = sums[:, :6] / sums[:, 6:7]
        return finish_cloud(_numpy(means[:, :3]), _numpy(means[:, 3:]), config)


class _VoxelIds:
    """Each point's voxel number (voxels numbered in key order) and how many voxels."""

    def __init__(self, ids: torch.Tensor, count: int):
        self.ids = ids
        self.count = count


def _voxel_ids(xyz: torch.Tensor, voxel_size: float) -> _VoxelIds:
    """xyz [3, N] float64 -> open3d's voxel of each point, voxels numbered in key order."""
    if xyz.shape[1] == 0:
        return _VoxelIds(torch.zeros(0, dtype=torch.long, device=xyz.device), 0)
    origin = xyz.min(dim=1).values - voxel_size * 0.5
    index = torch.floor((xyz - origin[:, None]) / voxel_size).long()
    dims = index.max(dim=1).values + 1
    key = (index[0] * dims[1] + index[1]) * dims[2] + index[2]
    # Runs of equal neighbours first: the sort then sees ~7x fewer keys on a depth image.
    run_keys, run_lengths = torch.unique_consecutive(key, return_counts=True)
    voxel_keys, run_ids = torch.unique(run_keys, sorted=True, return_inverse=True)
    return _VoxelIds(torch.repeat_interleave(run_ids, run_lengths), len(voxel_keys))


def _numpy(values: torch.Tensor) -> np.ndarray:
    return values.contiguous().cpu().numpy()
