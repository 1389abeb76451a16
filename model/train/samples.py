"""One training sample: augmented observation cloud and normalised camera-frame action chunk."""

from __future__ import annotations

import numpy as np

from ...protocol.rotation import matrix_to_rot6d
from ..config import ProcessingConfig
from ..postprocess import normalize_actions
from ..preprocess import Cloud
from .augment import AugmentConfig, color_jitter, spatial_augmentation
from .dataset import DemoDataset


def make_sample(
    dataset: DemoDataset, index: int, augment: AugmentConfig, rng: np.random.Generator
) -> tuple[Cloud, np.ndarray]:
    """(cloud as the network sees it, actions [T, 10] normalised), as the official __getitem__ builds them."""
    processing: ProcessingConfig = dataset.processing
    frame = dataset.observation(index)
    xyz, rgb = frame.xyz, frame.rgb.astype(np.float64)
    if augment.jitter and rng.random() < augment.jitter_prob:
        rgb = color_jitter(rgb, frame.grey_mean, augment, rng)
    poses, widths = dataset.targets(index)
    if augment.spatial:
        xyz, poses = spatial_augmentation(xyz, poses, augment, rng)
    actions = np.concatenate([poses[:, :3, 3], matrix_to_rot6d(poses[:, :3, :3]), widths[:, None]], axis=1)
    rgb_norm = (rgb.astype(np.float32) - np.asarray(processing.img_mean)) / np.asarray(processing.img_std)
    feats = np.concatenate([xyz, rgb_norm], axis=1).astype(np.float32)
    coords = (feats[:, :3] / np.float32(processing.voxel_size)).astype(np.int32)  # truncates, as the official cast
    return Cloud(feats=feats, coords=coords), normalize_actions(actions, processing)
