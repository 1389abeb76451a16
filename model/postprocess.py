"""Normalised policy output -> camera-frame actions (numpy; the official eval arithmetic)."""

from __future__ import annotations

import numpy as np

from ..protocol.messages import ACTION_LAYOUT
from .config import ProcessingConfig


def unnormalize_actions(normalized: np.ndarray, config: ProcessingConfig) -> np.ndarray:
    """[..., 10] in [-1, 1] -> [..., 10] float32, camera frame.

    Matches the official dtypes: (a + 1) / 2 in float32, translation scaled by float64
    ranges and stored as float32, width scaled in float32; rot6d passes through.
    """
    normalized = np.asarray(normalized, dtype=np.float32)
    if normalized.shape[-1] != len(ACTION_LAYOUT):
        raise ValueError(f"actions must have {len(ACTION_LAYOUT)} values per step, got {normalized.shape}")
    half = (normalized + 1) / 2
    lo, hi = np.asarray(config.trans_min), np.asarray(config.trans_max)
    out = normalized.copy()
    out[..., :3] = (half[..., :3] * (hi - lo) + lo).astype(np.float32)
    out[..., 9] = half[..., 9] * np.float32(config.max_gripper_width)
    return out


def normalize_actions(actions: np.ndarray, config: ProcessingConfig) -> np.ndarray:
    """Inverse of `unnormalize_actions` (training-time normalisation), float32."""
    actions = np.asarray(actions, dtype=np.float64)
    lo, hi = np.asarray(config.trans_min), np.asarray(config.trans_max)
    out = actions.copy()
    out[..., :3] = (actions[..., :3] - lo) / (hi - lo) * 2 - 1
    out[..., 9] = actions[..., 9] / config.max_gripper_width * 2 - 1
    return out.astype(np.float32)
