"""The `exact` preprocessing: open3d 0.20's output replayed in numpy, without open3d.

Back-projection (`backproject`) and voxel averaging (`voxel_grid`) give bit-identical
float64 rows in open3d's order, so the cloud equals the official one bit for bit. Single
threaded numpy throughout: the result cannot depend on the thread count.
"""

from __future__ import annotations

import numpy as np

from ..protocol.frames import RGBD
from .backproject import FrameBlocks
from .cloud import Cloud, check_point_array, finish_cloud
from .config import ProcessingConfig
from .voxel_grid import Grid, VoxelMeans, point_rows, voxel_down_sample, voxel_means


class ExactPreprocessor:
    name = "exact"

    def frame(self, frame: RGBD, config: ProcessingConfig) -> Cloud:
        blocks = FrameBlocks(frame, config.depth_trunc)
        if blocks.count == 0:
            return _finish(voxel_down_sample(np.zeros((3, 0)), np.zeros((3, 0)), config.voxel_size), config)
        return _finish(voxel_means(blocks, Grid(*blocks.bounds(), config.voxel_size)), config)

    def points(self, points: np.ndarray, config: ProcessingConfig) -> Cloud:
        check_point_array(points)
        return _finish(voxel_down_sample(*point_rows(points), config.voxel_size), config)


def _finish(means: VoxelMeans, config: ProcessingConfig) -> Cloud:
    return finish_cloud(means.points, means.colors, config)
