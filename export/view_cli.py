"""rise-view: draw what the policy sees in one frame (clouds, crop box, token cells, trajectory, warnings)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from ..protocol.arguments import add_options, build_config
from ..protocol.command_line import EXIT_USAGE, configure_logging
from ..protocol.options import option
from .bundle import BundleError
from .infer_cli import InferConfig, build_pipeline, check_noise_shape, read_input

if TYPE_CHECKING:
    import numpy as np

    from ..protocol.calibration import Calibration

Vec3 = tuple[float, float, float]

DESCRIPTION = """\
Run a RISE checkpoint on one recorded frame (or point cloud) and draw what the policy sees, as one PNG.

Three projections (top, front, side) of the back-projected cloud (faint grey), the workspace
crop box (dashed), the points that survive the crop and voxelisation in their true colours
(what the encoder gets), the encoder's token cells (orange squares) and the predicted action
chunk (positions coloured by step, gripper axes every few steps), in the camera frame; with
--calib the same again in the robot base frame with the base axes. A side panel lists pixels
with depth, depth median and range, points in the workspace, voxels, tokens and the warnings a
server would send for this frame (docs/protocol.md). A frame whose crop is empty still gets
its picture (without actions): that is usually the frame you need to look at.

The model options are rise-infer's (--engine, --preset, --device, ...). --workspace-min/max
draw and run with another crop box, to compare it with the one the policy was trained with.
"""

EPILOG = """\
examples:
  rise-view --ckpt policy_last.ckpt --frames recordings/run1 --index 0 --out view.png
  rise-view --ckpt policy_last.ckpt --frames recordings/run1 --calib calib/1700000000 \\
            --camera-serial 750612070851 --out view.png --ply view.ply
  rise-view --ckpt policy_last.ckpt --cloud cloud.npy --out view.png
"""


@dataclass(frozen=True)
class ViewConfig(InferConfig):
    """One rise-view run: rise-infer's model and input options, and what to draw."""

    out: Path = option("the PNG to write", metavar="FILE")
    ply: Path | None = option(
        "also write the encoder's input cloud and the trajectory as a coloured PLY (open3d, MeshLab)",
        None,
        metavar="FILE",
    )
    calib: Path | None = option(
        "camera -> base calibration: an official calib/<timestamp>/ folder (with --camera-serial), or a "
        "JSON/YAML file {matrix: 4x4, direction: camera_to_base|base_to_camera}; adds the base-frame views",
        None,
        metavar="PATH",
    )
    camera_serial: str | None = option("the global camera's serial in an official calib folder", None)
    workspace_min: Vec3 | None = option(
        "crop box minimum to try instead of the model's (camera frame, m)", None, metavar="M"
    )
    workspace_max: Vec3 | None = option(
        "crop box maximum to try instead of the model's (camera frame, m)", None, metavar="M"
    )
    dpi: int = option("image resolution, dots per inch (the figure is 19 inches wide)", 90)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.calib is not None and self.calib.is_dir() and not self.camera_serial:
            raise ValueError(f"--calib {self.calib} is an official calib folder: name the camera with --camera-serial")
        if not 30 <= self.dpi <= 300:
            raise ValueError(f"--dpi must be between 30 and 300, got {self.dpi}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-view", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_options(p, ViewConfig)
    return p


def read_calibration(config: ViewConfig) -> Calibration | None:
    from ..protocol.calibration import load_calibration, load_official_calibration

    if config.calib is None:
        return None
    if config.calib.is_dir():
        assert config.camera_serial is not None  # ViewConfig checked it
        return load_official_calibration(config.calib, config.camera_serial)
    return load_calibration(config.calib)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging("INFO")
    from ..protocol.calibration import CalibrationError

    try:
        config = build_config(ViewConfig, args)
        source, noise = read_input(config)
        calibration = read_calibration(config)
    except (FileNotFoundError, ValueError, CalibrationError) as exc:
        return _fail(exc)
    from ..model.checkpoint import CheckpointError
    from ..model.policy import EmptyCloudError
    from .devices import DeviceError
    from .exporter import ExportError

    try:
        pipeline = build_pipeline(config)
        scene = view_scene(config, pipeline, source, noise, calibration)
    except (CheckpointError, BundleError, DeviceError, ExportError, EmptyCloudError, ValueError) as exc:
        return _fail(exc)
    from .view_render import render_png

    config.out.parent.mkdir(parents=True, exist_ok=True)
    config.out.write_bytes(render_png(scene, dpi=config.dpi))
    if config.ply is not None:
        from .ply import scene_points, write_ply

        write_ply(config.ply, *scene_points(scene))
    d = scene.diagnostics
    print(
        f"{d.points_in_workspace} of {d.points} points in the workspace, {d.voxels} voxels, "
        f"{len(scene.cells)} token cells, {d.tokens} tokens -> {config.out}"
        + (f" and {config.ply}" if config.ply else "")
    )
    for warning in d.warnings:
        print(f"warning {warning.code}: {warning.message}")
    return 0


def view_scene(config: ViewConfig, pipeline, source, noise: np.ndarray | None, calibration: Calibration | None):
    """Prepare (with the crop box to try), run, and collect the scene; an empty crop is drawn without actions."""
    import numpy as np

    from ..model.cloud import Cloud
    from ..model.inference import noise_from_seed, prepare_checked
    from ..model.policy import EmptyCloudError
    from .view_scene import build_scene

    model, processing = pipeline.config, pipeline.processing
    if config.workspace_min is not None or config.workspace_max is not None:
        processing = replace(
            processing,
            workspace_min=config.workspace_min or processing.workspace_min,
            workspace_max=config.workspace_max or processing.workspace_max,
        )
    noise = (
        check_noise_shape(noise, config.noise, model.num_action, model.action_dim)
        if noise is not None
        else noise_from_seed(config.seed, model.num_action, model.action_dim)
    )
    try:
        cloud = prepare_checked(source, processing, getattr(pipeline, "preprocessor", None))
    except EmptyCloudError as exc:
        print(f"rise-view: the model did not run: {exc}", file=sys.stderr)
        cloud, actions, tokens = Cloud(np.zeros((0, 6), np.float32), np.zeros((0, 3), np.int32)), None, None
    else:
        chunk = pipeline.run([cloud], noise[None]).chunks[0]
        actions, tokens = chunk.actions, chunk.num_tokens
    if actions is None:
        actions = np.zeros((0, model.action_dim))
    title = f"{config.frames.name} #{config.index}" if config.frames else str(config.cloud)
    base = calibration.base_from_camera if calibration is not None else None
    return build_scene(source, cloud, actions, tokens, processing, model, title=title, base_from_camera=base)


def _fail(exc: Exception) -> int:
    print(f"rise-view: error: {exc}", file=sys.stderr)
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
