"""What rise-view draws, computed once: the clouds, token cells, trajectory and diagnostics of one frame.

Kept apart from the drawing (view_render.py) so the server's /debug page and the PLY writer use
the same values. Everything is in the camera frame; `base_from_camera`, when known, maps it to
the robot base.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.backproject import backproject
from ..model.cloud import Cloud
from ..model.config import ProcessingConfig, RiseConfig
from ..model.diagnostics import FEW_TOKENS, add_model_counts, measure_input
from ..protocol.diagnostics import Diagnostics
from ..protocol.frames import RGBD
from ..protocol.scene import Scene

__all__ = ["MAX_RAW_POINTS", "ViewScene", "build_scene", "encoder_scene", "scene_view", "token_cells"]

MAX_RAW_POINTS = 30_000  # the faint background cloud: enough to see the scene, light enough to draw


@dataclass(frozen=True)
class ViewScene:
    """One frame as the policy saw it.

    raw_xyz: float32 [M, 3], every k-th back-projected point (all of them, before the crop).
    cloud_xyz / cloud_rgb: float32 [N, 3] / uint8 [N, 3], the voxel means inside the workspace box,
    the encoder's input, in their true colours. cells: int64 [C, 3], the encoder's output cells
    (a cell spans cell_size metres per axis, from cells * cell_size). actions: [T, 10] camera frame.
    origin: (label, value) rows saying who computed it, when that was a server (rise-view --server).
    """

    raw_xyz: np.ndarray
    cloud_xyz: np.ndarray
    cloud_rgb: np.ndarray
    cells: np.ndarray
    cell_size: float
    actions: np.ndarray
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    diagnostics: Diagnostics
    title: str = ""
    base_from_camera: np.ndarray | None = None
    origin: tuple[tuple[str, str], ...] = ()


def token_cells(coords: np.ndarray, stride: int) -> np.ndarray:
    """The distinct encoder output cells of int voxel coordinates [N, 3] (strided sparse convs floor),
    in lexicographic order. One flat key per row: ~20x faster than np.unique(axis=0) (ms per frame)."""
    cells = np.floor_divide(np.asarray(coords, dtype=np.int64).reshape(-1, 3), stride)
    if not len(cells):
        return cells
    low = cells.min(axis=0)
    span = tuple(int(n) for n in cells.max(axis=0) - low + 1)
    keys = np.unique(np.ravel_multi_index(tuple((cells - low).T), span))
    return np.stack(np.unravel_index(keys, span), axis=1).astype(np.int64) + low


def encoder_scene(cloud: Cloud, processing: ProcessingConfig, model: RiseConfig) -> Scene:
    """What the encoder got: the cloud's voxel means in their true colours, and its output cells."""
    rgb = cloud.feats[:, 3:].astype(np.float64) * np.asarray(processing.img_std) + np.asarray(processing.img_mean)
    return Scene(
        points=np.ascontiguousarray(cloud.feats[:, :3], dtype=np.float32),
        colors=np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8),
        token_cells=token_cells(cloud.coords, model.encoder_stride),
        cell_size=processing.voxel_size * model.encoder_stride,
    )


def build_scene(
    source: RGBD | np.ndarray,
    cloud: Cloud,
    actions: np.ndarray,
    tokens: int | None,
    processing: ProcessingConfig,
    model: RiseConfig,
    title: str = "",
    base_from_camera: np.ndarray | None = None,
    diagnostics: Diagnostics | None = None,
    few_tokens: int = FEW_TOKENS,
) -> ViewScene:
    """`diagnostics` given (e.g. a server's) are shown as they are; otherwise they are measured here
    (`few_tokens`: the model's warning threshold, `few_tokens_below` of its training record)."""
    if diagnostics is None:
        diagnostics = add_model_counts(measure_input(source, processing), len(cloud), tokens, few_tokens)
    scene = encoder_scene(cloud, processing, model)
    return scene_view(source, scene, actions, processing, diagnostics, title, base_from_camera)


def scene_view(
    source: RGBD | np.ndarray,
    scene: Scene,
    actions: np.ndarray,
    processing: ProcessingConfig,
    diagnostics: Diagnostics,
    title: str = "",
    base_from_camera: np.ndarray | None = None,
    origin: tuple[tuple[str, str], ...] = (),
) -> ViewScene:
    """What to draw from the encoder's `scene` (computed here or by a server) and the frame it came from.

    The faint background is the frame back-projected here: it is only the frame.
    """
    if isinstance(source, np.ndarray):
        raw = np.asarray(source[:, :3], dtype=np.float32)
    else:
        raw = backproject(source, processing.depth_trunc)[0].T.astype(np.float32)
    raw = raw[:: max(1, -(-len(raw) // MAX_RAW_POINTS))]
    return ViewScene(
        raw_xyz=raw,
        cloud_xyz=scene.points,
        cloud_rgb=scene.colors,
        cells=scene.token_cells.astype(np.int64),
        cell_size=scene.cell_size,
        actions=np.asarray(actions, dtype=np.float64),
        workspace_min=processing.workspace_min,
        workspace_max=processing.workspace_max,
        diagnostics=diagnostics,
        title=title,
        base_from_camera=base_from_camera,
        origin=origin,
    )
