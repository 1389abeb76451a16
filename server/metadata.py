"""The metadata message that describes a served bundle."""

from __future__ import annotations

from ..export.bundle import Bundle
from ..protocol.images import COLOR_ENCODINGS, DEPTH_ENCODINGS
from ..protocol.scene import WANTS
from ..protocol.wire import MAX_IMAGE_SIDE, ModelMetadata


def build_metadata(bundle: Bundle, model_name: str, untrained: bool, max_payload_bytes: int) -> ModelMetadata:
    manifest = bundle.manifest
    model = manifest["model"]
    return ModelMetadata(
        model_id=bundle.model_id,
        model_name=model_name,
        untrained=untrained,
        horizon=int(model["horizon"]),
        action_dim=int(model["action_dim"]),
        action_layout=tuple(model["action_layout"]),
        action_frame=model["action_frame"],
        config=model["config"],
        processing=model["processing"],
        diffusion=manifest["diffusion"],
        training=bundle.training,
        inputs={
            "color": {"dtype": "uint8", "shape": "[H, W, 3] RGB", "encodings": list(COLOR_ENCODINGS)},
            "depth": {
                "dtype": "uint16",
                "shape": "[H, W], registered to colour",
                "encodings": list(DEPTH_ENCODINGS),
                "units": "metres = value * depth_scale; 0 = no measurement",
            },
            "intrinsics": "colour camera [fx, fy, cx, cy] in pixels",
            "max_image_side": MAX_IMAGE_SIDE,
            "max_payload_bytes": max_payload_bytes,
            "noise": f"optional float32 [{model['horizon']}, {model['action_dim']}]",
            "want": list(WANTS),  # extras a request may ask for; a server without this key knows none
        },
    )
