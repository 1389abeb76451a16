"""The `open3d` preprocessing: the official eval pipeline's own open3d calls (for checking).

Importing this module imports open3d, so the registry loads it only when it is chosen.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..protocol.frames import RGBD
from .cloud import Cloud, check_point_array, finish_cloud
from .config import ProcessingConfig


def rgbd_to_points(frame: RGBD, config: ProcessingConfig) -> o3d.geometry.PointCloud:
    """Back-project every pixel with 0 < depth < depth_trunc (open3d, identity extrinsic)."""
    # numpy declares the buffer protocol to type checkers only from Python 3.12 on
    color = o3d.geometry.Image(np.ascontiguousarray(frame.color))  # type: ignore[call-overload]
    depth = o3d.geometry.Image(frame.depth_metres())  # type: ignore[call-overload]
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        color, depth, depth_scale=1.0, depth_trunc=config.depth_trunc, convert_rgb_to_intensity=False
    )
    k = frame.intrinsics
    intrinsic = o3d.camera.PinholeCameraIntrinsic(frame.width, frame.height, k.fx, k.fy, k.cx, k.cy)
    return o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)


def array_to_points(points: np.ndarray) -> o3d.geometry.PointCloud:
    """[N, 6] xyz metres + rgb in [0, 1] (camera frame) -> open3d cloud."""
    check_point_array(points)
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(points[:, :3].astype(np.float64))
    cloud.colors = o3d.utility.Vector3dVector(points[:, 3:].astype(np.float64))
    return cloud


def down_sample(points: o3d.geometry.PointCloud, config: ProcessingConfig) -> tuple[np.ndarray, np.ndarray]:
    """open3d's voxel_down_sample: (points, colors) float64 [M, 3] in its row order."""
    down = points.voxel_down_sample(config.voxel_size)
    return np.asarray(down.points), np.asarray(down.colors)


class Open3dPreprocessor:
    name = "open3d"

    def frame(self, frame: RGBD, config: ProcessingConfig) -> Cloud:
        return finish_cloud(*down_sample(rgbd_to_points(frame, config), config), config)

    def points(self, points: np.ndarray, config: ProcessingConfig) -> Cloud:
        return finish_cloud(*down_sample(array_to_points(points), config), config)
