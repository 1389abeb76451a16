"""The `workspace` preprocessing: exact's cloud up to row order, averaging only what the crop keeps.

The official pipeline averages every voxel of the view and then crops to the workspace box;
when the box holds a small part of the view (a tabletop crop that leaves out the table, the
floor and the room) most of that averaging is thrown away. Here the grid is still open3d's
(its origin comes from the whole cloud), but only the voxels whose mean can land in the box
are averaged, each with all its points in their order (`Grid.meets`), so every row the crop
keeps is exact's, bit for bit. Rows come in order of each voxel's first pixel, not open3d's
hash order, so this suits training (where row order carries no meaning) rather than
bit-for-bit parity with the official eval.

Where the compiled voxel sums are built (`voxel_kernel`), a frame is averaged whole in C and then
cropped: the same rows in the same order (the near-box voxels' first pixels come in the order
of all voxels' first pixels), and faster than the numpy pass even when the box is a small part
of the view.
"""

from __future__ import annotations

import numpy as np

from ..protocol.frames import RGBD
from . import voxel_kernel
from .backproject import FrameBlocks
from .cloud import Cloud, check_point_array, finish_cloud
from .config import ProcessingConfig
from .voxel_grid import ArrayBlocks, Grid, PointBlocks, point_rows, voxel_means_first_seen

# the crop compares float32 means with the bounds: a voxel whose float64 mean lies this close
# outside may still be kept, so it is averaged too (float32 spacing near 10 m is ~1e-6 m)
SLACK_M = 1e-4


class WorkspacePreprocessor:
    name = "workspace"

    def __init__(self, compiled: bool | None = None):
        """compiled: frames through the compiled voxel sums (True), the numpy pass (False), or the
        compiled sums where they were built (None)."""
        self.compiled = voxel_kernel.use_compiled(compiled)

    def frame(self, frame: RGBD, config: ProcessingConfig) -> Cloud:
        if self.compiled:
            means = voxel_kernel.frame_voxel_means(frame, config.depth_trunc, config.voxel_size, open3d_order=False)
            return finish_cloud(means.points, means.colors, config)
        blocks = FrameBlocks(frame, config.depth_trunc)
        if blocks.count == 0:
            return _empty(config)
        return _near_box_means(blocks, Grid(*blocks.bounds(), config.voxel_size), config)

    def points(self, points: np.ndarray, config: ProcessingConfig) -> Cloud:
        check_point_array(points)
        if len(points) == 0:
            return _empty(config)
        xyz, rgb = point_rows(points)
        return _near_box_means(ArrayBlocks(xyz, rgb), Grid.around(xyz, config.voxel_size), config)


def _near_box_means(blocks: PointBlocks, grid: Grid, config: ProcessingConfig) -> Cloud:
    low = np.asarray(config.workspace_min, dtype=np.float64) - SLACK_M
    high = np.asarray(config.workspace_max, dtype=np.float64) + SLACK_M
    kept = []
    for block in range(len(blocks)):
        # coordinates first, colours only for bands that keep a point (colouring every point once
        # instead was no faster in bench/train_frames.py: the ratio to exact stayed at ~3.2x)
        near = grid.meets(blocks.xyz(block), low, high)
        if near.any():
            kept.append(blocks.values(block)[:, near])
    if not kept:
        return _empty(config)
    values = np.concatenate(kept, axis=1)
    means = voxel_means_first_seen(
        ArrayBlocks(np.ascontiguousarray(values[:3]), np.ascontiguousarray(values[3:])), grid
    )
    return finish_cloud(means.points, means.colors, config)


def _empty(config: ProcessingConfig) -> Cloud:
    return finish_cloud(np.zeros((0, 3)), np.zeros((0, 3)), config)
