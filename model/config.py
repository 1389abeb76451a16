"""Configuration values for the RISE network and its input/output conventions.

Two frozen dataclasses: `RiseConfig` (architecture sizes, what a checkpoint's tensor
shapes imply) and `ProcessingConfig` (workspace, voxel size, normalisation ranges: code
constants in the official repository, not stored in checkpoints).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ..protocol.options import option

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class RiseConfig:
    """Architecture of the official RISE policy (defaults = the official constructor)."""

    num_action: int = option("action horizon T (chunk length); must be even for the U-Net", 20)
    input_dim: int = option("per-point feature channels (xyz + normalised rgb)", 6)
    obs_feature_dim: int = option("sparse encoder output width = token width", 512)
    action_dim: int = option("3 translation + 6 rot6d + 1 gripper width", 10)
    hidden_dim: int = option("transformer d_model; must equal obs_feature_dim", 512)
    nheads: int = option("attention heads", 8)
    num_encoder_layers: int = option("transformer encoder layers", 4)
    num_decoder_layers: int = option("transformer decoder layers", 1)
    dim_feedforward: int = option("transformer FFN width (the official scripts always use 2048)", 2048)
    max_num_token: int = option("tokens kept per sample, in encoder row order", 100)
    encoder_init_dim: int = option("ResNet14 stem width", 64)
    encoder_planes: tuple[int, int, int, int] = option("ResNet14 block widths", (64, 128, 256, 512))
    diffusion_step_embed_dim: int = option("U-Net diffusion-step embedding width", 256)
    down_dims: tuple[int, ...] = option("U-Net level widths", (256, 512))
    unet_kernel_size: int = option("U-Net Conv1d kernel size", 5)
    unet_groups: int = option("U-Net GroupNorm groups", 8)
    num_train_timesteps: int = option("DDIM training timesteps", 100)
    num_inference_steps: int = option("DDIM inference steps", 20)

    def __post_init__(self) -> None:
        positive = [f.name for f in fields(self) if isinstance(getattr(self, f.name), int)]
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"RiseConfig.{name} must be positive, got {getattr(self, name)}")
        if self.hidden_dim != self.obs_feature_dim:
            raise ValueError(
                f"hidden_dim ({self.hidden_dim}) must equal obs_feature_dim ({self.obs_feature_dim}): "
                "RISE feeds the encoder tokens to the transformer without a projection"
            )
        if (self.obs_feature_dim // 3) % 2 or (self.obs_feature_dim - 2 * (self.obs_feature_dim // 3)) % 2:
            raise ValueError(
                f"obs_feature_dim {self.obs_feature_dim} splits into x/y/z positional channels of odd width; "
                "each axis needs sin/cos pairs (e.g. 96, 128, 192, 384, 512)"
            )
        if self.hidden_dim % self.nheads:
            raise ValueError(f"hidden_dim {self.hidden_dim} is not divisible by nheads {self.nheads}")
        if self.num_action % 2:
            raise ValueError(f"num_action must be even (the U-Net halves and doubles it), got {self.num_action}")
        if self.num_train_timesteps % self.num_inference_steps:
            raise ValueError("num_train_timesteps must be a multiple of num_inference_steps")
        if len(self.encoder_planes) != 4:
            raise ValueError(f"encoder_planes must have 4 entries (ResNet14), got {self.encoder_planes}")
        if len(self.down_dims) < 1:
            raise ValueError("down_dims needs at least one level")

    @property
    def encoder_stride(self) -> int:
        """Voxels per encoder output cell along each axis: the stem's sum pool and each ResNet14 block halve."""
        return 2 * 2 ** len(self.encoder_planes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RiseConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown RiseConfig fields: {sorted(unknown)}")
        converted: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**converted)


@dataclass(frozen=True)
class ProcessingConfig:
    """Pre- and post-processing constants of the official eval pipeline (camera frame, metres)."""

    voxel_size: float = option("voxel edge in metres (voxel_down_sample and integer coordinates)", 0.005)
    depth_trunc: float = option("depths at or beyond this many metres are dropped (open3d default)", 3.0)
    workspace_min: Vec3 = option("camera-frame crop box minimum, metres (inclusive)", (-0.5, -0.5, 0.0))
    workspace_max: Vec3 = option("camera-frame crop box maximum, metres (inclusive)", (0.5, 0.5, 1.0))
    trans_min: Vec3 = option("translation normalisation minimum, metres", (-0.5, -0.5, 0.0))
    trans_max: Vec3 = option("translation normalisation maximum, metres", (0.5, 0.5, 1.0))
    max_gripper_width: float = option("gripper width normalisation range, metres", 0.11)
    img_mean: Vec3 = option("ImageNet colour mean", (0.485, 0.456, 0.406))
    img_std: Vec3 = option("ImageNet colour standard deviation", (0.229, 0.224, 0.225))

    def __post_init__(self) -> None:
        for name in ("voxel_size", "depth_trunc", "max_gripper_width"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ProcessingConfig.{name} must be a positive finite number, got {value}")
        for lo_name, hi_name in (("workspace_min", "workspace_max"), ("trans_min", "trans_max")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if len(lo) != 3 or len(hi) != 3:
                raise ValueError(f"{lo_name}/{hi_name} must have 3 entries")
            if not all(math.isfinite(a) and math.isfinite(b) and a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"{lo_name} must be below {hi_name} on every axis: {lo} vs {hi}")
        if any(s <= 0 for s in self.img_std):
            raise ValueError("img_std must be positive")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ProcessingConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown ProcessingConfig fields: {sorted(unknown)}")
        converted: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**converted)


# Checkpoints trained before the official commit 76d94ae (February 2025) used a smaller
# translation normalisation range; feeding them the new one silently scales every action.
PROCESSING_PRESETS: dict[str, ProcessingConfig] = {
    "official": ProcessingConfig(),
    "legacy-2024": ProcessingConfig(trans_min=(-0.35, -0.35, 0.0), trans_max=(0.35, 0.35, 0.7)),
}


def processing_preset(name: str) -> ProcessingConfig:
    try:
        return PROCESSING_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown processing preset {name!r}; choose one of {sorted(PROCESSING_PRESETS)}") from None


__all__ = ["PROCESSING_PRESETS", "ProcessingConfig", "RiseConfig", "processing_preset", "replace"]
