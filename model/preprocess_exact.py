"""The `exact` preprocessing: open3d 0.20's output replayed in numpy, without open3d.

Back-projection (`backproject`) and voxel averaging (`voxel_grid`) give bit-identical
float64 rows in open3d's order, so the cloud equals the official one bit for bit. With
threads > 1 a helper thread finds half the points' voxels and sums the voxels' coordinates
while the caller finds the other half and sums their colours: every sum still runs point by
point, so the cloud is the same at any thread count.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from functools import cached_property

import numpy as np

from ..protocol.frames import RGBD
from .backproject import FrameBlocks
from .cloud import Cloud, check_point_array, finish_cloud
from .config import ProcessingConfig
from .voxel_grid import Grid, VoxelMeans, point_rows, voxel_down_sample, voxel_means


class ExactPreprocessor:
    name = "exact"

    def __init__(self, threads: int = 1):
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.threads = threads

    @cached_property
    def _helper(self) -> ThreadPoolExecutor | None:
        # the work splits in two (coordinates, colours), so one helper is all more threads can use;
        # created on first use, by the caller's thread, whose scheduling priority it inherits
        return ThreadPoolExecutor(max_workers=1, thread_name_prefix="rise-exact") if self.threads > 1 else None

    def frame(self, frame: RGBD, config: ProcessingConfig) -> Cloud:
        blocks = FrameBlocks(frame, config.depth_trunc)
        if blocks.count == 0:
            return _finish(voxel_down_sample(np.zeros((3, 0)), np.zeros((3, 0)), config.voxel_size), config)
        return _finish(voxel_means(blocks, Grid(*blocks.bounds(), config.voxel_size), self._helper), config)

    def points(self, points: np.ndarray, config: ProcessingConfig) -> Cloud:
        check_point_array(points)
        return _finish(voxel_down_sample(*point_rows(points), config.voxel_size, self._helper), config)


def _finish(means: VoxelMeans, config: ProcessingConfig) -> Cloud:
    return finish_cloud(means.points, means.colors, config)
