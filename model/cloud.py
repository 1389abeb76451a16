"""The policy's input cloud and the official steps after voxel down-sampling.

Every preprocessing strategy (`rise_serve.model.preprocess`) ends here: float32 voxel
means, the inclusive workspace crop, ImageNet colour normalisation, int32 coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


def check_point_array(points: np.ndarray) -> None:
    """A raw cloud must be finite [N, 6]: xyz metres + rgb in [0, 1], camera frame."""
    if points.ndim != 2 or points.shape[1] != 6:
        raise ValueError(f"a point array must be [N, 6] (xyz + rgb), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("point array contains NaN or infinite values")


def finish_cloud(points: np.ndarray, colors: np.ndarray, config: ProcessingConfig) -> Cloud:
    """Voxel means (float64 [M, 3] each, in row order) -> the official policy input."""
    xyz = points.astype(np.float32)
    rgb = colors.astype(np.float32)
    # float32 values against float64 bounds, inclusive, as the official crop compares them.
    lo, hi = np.asarray(config.workspace_min), np.asarray(config.workspace_max)
    inside = np.all((xyz >= lo) & (xyz <= hi), axis=1)
    xyz, rgb = xyz[inside], rgb[inside]
    rgb_norm = (rgb - np.asarray(config.img_mean)) / np.asarray(config.img_std)  # float64, as numpy promotes
    feats = np.concatenate([xyz, rgb_norm], axis=-1).astype(np.float32)
    coords = (feats[:, :3] / np.float32(config.voxel_size)).astype(np.int32)  # truncates toward zero
    return Cloud(feats=feats, coords=coords)
