"""RGB-D frame -> RISE input cloud, exactly as the official eval pipeline builds it.

Steps (rise-reference §3, official-golden README): depth to float32 metres, open3d
back-projection with the colour intrinsics and 3 m truncation, `voxel_down_sample` on the
whole cloud, float32, inclusive workspace crop, ImageNet colour normalisation, int32
truncation of xyz / voxel_size. open3d's output row order decides which duplicate voxel
survives later, so the open3d calls themselves are kept rather than re-implemented.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..protocol.frames import RGBD
from .config import ProcessingConfig


@dataclass(frozen=True)
class Cloud:
    """The policy input for one frame, before duplicate removal (official row order).

    feats: float32 [N, 6] = xyz metres (camera frame) + normalised rgb.
    coords: int32 [N, 3] = trunc(xyz / voxel_size).
    """

    feats: np.ndarray
    coords: np.ndarray

    def __len__(self) -> int:
        return int(self.feats.shape[0])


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
    if points.ndim != 2 or points.shape[1] != 6:
        raise ValueError(f"a point array must be [N, 6] (xyz + rgb), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("point array contains NaN or infinite values")
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(points[:, :3].astype(np.float64))
    cloud.colors = o3d.utility.Vector3dVector(points[:, 3:].astype(np.float64))
    return cloud


def points_to_cloud(points: o3d.geometry.PointCloud, config: ProcessingConfig) -> Cloud:
    """Voxel-average the whole cloud, crop to the workspace, normalise colours, voxelise."""
    down = points.voxel_down_sample(config.voxel_size)
    xyz = np.asarray(down.points).astype(np.float32)
    rgb = np.asarray(down.colors).astype(np.float32)
    # float32 values against float64 bounds, inclusive, as the official crop compares them.
    lo, hi = np.asarray(config.workspace_min), np.asarray(config.workspace_max)
    inside = np.all((xyz >= lo) & (xyz <= hi), axis=1)
    xyz, rgb = xyz[inside], rgb[inside]
    rgb_norm = (rgb - np.asarray(config.img_mean)) / np.asarray(config.img_std)  # float64, as numpy promotes
    feats = np.concatenate([xyz, rgb_norm], axis=-1).astype(np.float32)
    coords = (feats[:, :3] / np.float32(config.voxel_size)).astype(np.int32)  # truncates toward zero
    return Cloud(feats=feats, coords=coords)


def prepare_frame(frame: RGBD, config: ProcessingConfig) -> Cloud:
    return points_to_cloud(rgbd_to_points(frame, config), config)


def prepare_array(points: np.ndarray, config: ProcessingConfig) -> Cloud:
    return points_to_cloud(array_to_points(points), config)
