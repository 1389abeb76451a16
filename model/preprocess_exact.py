"""The `exact` preprocessing: open3d 0.20's output replayed without open3d.

Back-projection and voxel averaging give bit-identical float64 rows in open3d's order, so the
cloud equals the official one bit for bit. Frames go through the compiled voxel sums
(`voxel_kernel`, one pass in C) where `pip install` could build them, and through the numpy
replay (`backproject`, `voxel_grid`) otherwise; point arrays always take the numpy replay. With
threads > 1 a helper thread adds one of the two sums, coordinates or colours, while the caller
adds the other (the numpy replay also splits the voxel search): every sum still runs point by
point, so the cloud is the same at any thread count and through either path.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from functools import cache, cached_property

import numpy as np

from ..protocol.frames import RGBD
from . import voxel_kernel
from .backproject import FrameBlocks
from .cloud import Cloud, check_point_array, finish_cloud
from .config import ProcessingConfig
from .voxel_grid import Grid, VoxelMeans, point_rows, voxel_down_sample, voxel_means

log = logging.getLogger(__name__)


class ExactPreprocessor:
    name = "exact"

    def __init__(self, threads: int = 1, compiled: bool | None = None):
        """compiled: run frames through the compiled voxel sums (True), the numpy replay (False), or
        the compiled sums where they were built (None)."""
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.threads = threads
        self.compiled = voxel_kernel.use_compiled(compiled)
        if compiled is None and not self.compiled:
            _warn_numpy_replay()

    @cached_property
    def _helper(self) -> ThreadPoolExecutor | None:
        # the work splits in two (coordinates, colours), so one helper is all more threads can use;
        # created on first use, by the caller's thread, whose scheduling priority it inherits
        return ThreadPoolExecutor(max_workers=1, thread_name_prefix="rise-exact") if self.threads > 1 else None

    def frame(self, frame: RGBD, config: ProcessingConfig) -> Cloud:
        if self.compiled:
            means = voxel_kernel.frame_voxel_means(frame, config.depth_trunc, config.voxel_size, self._helper)
            return _finish(means, config)
        blocks = FrameBlocks(frame, config.depth_trunc)
        if blocks.count == 0:
            return _finish(voxel_down_sample(np.zeros((3, 0)), np.zeros((3, 0)), config.voxel_size), config)
        return _finish(voxel_means(blocks, Grid(*blocks.bounds(), config.voxel_size), self._helper), config)

    def points(self, points: np.ndarray, config: ProcessingConfig) -> Cloud:
        check_point_array(points)
        return _finish(voxel_down_sample(*point_rows(points), config.voxel_size, self._helper), config)


@cache
def _warn_numpy_replay() -> None:
    log.warning("exact preprocessing runs the numpy replay (the same clouds, 3-4x slower): %s", voxel_kernel.NOT_BUILT)


def _finish(means: VoxelMeans, config: ProcessingConfig) -> Cloud:
    return finish_cloud(means.points, means.colors, config)
