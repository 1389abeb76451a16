"""What rise-export writes, as one settings value (torch-free, so command lines can show it fast)."""

from __future__ import annotations

from dataclasses import dataclass

from ..model.config import PROCESSING_PRESETS, ProcessingConfig, processing_preset
from ..protocol.options import option
from .bundle import DIFFUSION_FILES

LEGACY_RANGES_HELP = "normalisation of checkpoints trained before Feb 2025 (translation +-0.35 m, z 0-0.7 m)"
DESIGNS = tuple(DIFFUSION_FILES)


@dataclass(frozen=True)
class ExportSettings:
    """Everything that changes what rise-export writes (and so keys the export cache)."""

    opset: int = option("ONNX opset of the exported graphs (17-20)", 17)
    preset: str = option(
        "normalisation preset: 'legacy-2024' for checkpoints trained before Feb 2025",
        "official",
        choices=tuple(PROCESSING_PRESETS),
        shortcuts={"legacy-ranges": ("legacy-2024", f"{LEGACY_RANGES_HELP}: --preset legacy-2024")},
    )
    steps: int = option("DDIM inference steps baked into the graph (the official setting is 20)", 20)
    design: str = option(
        "'unrolled': all DDIM steps in one graph (faster); 'step': one U-Net call per step",
        "unrolled",
        flag="--diffusion",
        choices=DESIGNS,
    )
    nheads: int | None = option("attention heads, when the checkpoint was not trained with the default 8", None)
    num_action: int | None = option("action horizon, when the checkpoint was not trained with the default 20", None)

    def __post_init__(self) -> None:
        if not 17 <= self.opset <= 20:  # 17 brings LayerNormalization
            raise ValueError(f"opset must be between 17 and 20, got {self.opset}")
        processing_preset(self.preset)
        if self.steps < 1:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.design not in DESIGNS:
            raise ValueError(f"design must be one of {DESIGNS}, got {self.design!r}")

    @property
    def processing(self) -> ProcessingConfig:
        return processing_preset(self.preset)

    def model_overrides(self) -> dict[str, int]:
        overrides = {"num_inference_steps": self.steps}
        if self.nheads is not None:
            overrides["nheads"] = self.nheads
        if self.num_action is not None:
            overrides["num_action"] = self.num_action
        return overrides
