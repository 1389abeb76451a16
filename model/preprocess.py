"""RGB-D frame (or raw [N, 6] cloud) -> RISE input cloud: a named registry of strategies.

The official eval pipeline (rise-reference §3, official-golden README): depth to float32
metres, open3d back-projection with the colour intrinsics and 3 m truncation,
`voxel_down_sample` of the whole cloud, then `cloud.finish_cloud` (float32, inclusive
workspace crop, ImageNet colour normalisation, int32 truncation of xyz / voxel_size).
open3d's voxel row order decides which duplicate voxel survives later, so it matters.

Strategies (`--preprocess`):
  exact   open3d 0.20's rows and row order, bit for bit, replayed in C or numpy (default; no open3d)
  open3d  open3d itself (needs it installed; for checking the replay)
  fast    torch on the inference device (CPU or CUDA); voxels in key order, not open3d's
  workspace  exact's rows in pixel order, after the workspace crop (training)
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Protocol

import numpy as np

from ..protocol.frames import RGBD
from .cloud import Cloud, check_point_array, finish_cloud
from .config import ProcessingConfig

__all__ = [
    "DEFAULT_PREPROCESS",
    "PREPROCESSORS",
    "PREPROCESS_HELP",
    "Cloud",
    "Preprocessor",
    "check_point_array",
    "finish_cloud",
    "make_preprocessor",
    "prepare_array",
    "prepare_frame",
]


class Preprocessor(Protocol):
    name: str

    def frame(self, frame: RGBD, config: ProcessingConfig) -> Cloud: ...

    def points(self, points: np.ndarray, config: ProcessingConfig) -> Cloud: ...


def _exact(device: str, threads: int) -> Preprocessor:
    from .preprocess_exact import ExactPreprocessor  # imports torch: command lines list the strategies without it

    return ExactPreprocessor(threads)


def _open3d(device: str, threads: int) -> Preprocessor:
    try:
        from .preprocess_open3d import Open3dPreprocessor
    except ImportError as exc:
        raise RuntimeError(
            f"--preprocess open3d needs open3d ({exc}); install it (pip install open3d-cpu) "
            "or use --preprocess exact, which gives the same cloud without it"
        ) from exc
    return Open3dPreprocessor()


def _fast(device: str, threads: int) -> Preprocessor:
    from .preprocess_fast import FastPreprocessor

    return FastPreprocessor(device)


def _workspace(device: str, threads: int) -> Preprocessor:
    from .preprocess_workspace import WorkspacePreprocessor

    return WorkspacePreprocessor()


PREPROCESSORS: dict[str, Callable[[str, int], Preprocessor]] = {
    "exact": _exact,
    "open3d": _open3d,
    "fast": _fast,
    "workspace": _workspace,
}
DEFAULT_PREPROCESS = "exact"
PREPROCESS_HELP = (
    "RGB-D -> point cloud: exact = the official open3d 0.20 cloud bit for bit, replayed in C "
    "(default; open3d not needed; in numpy, 3-4x slower, where no C compiler was found at install); "
    "open3d = open3d itself (for checking; must be installed); "
    "fast = torch on the inference device (meant for CUDA), the same voxels in key order instead of "
    "open3d's (normalised actions move by up to ~3e-3); workspace = exact's cloud in pixel order "
    "instead of open3d's, the same rows after the workspace crop (what rise-train uses; without the C "
    "build it averages only the voxels near the box)"
)


@cache
def make_preprocessor(name: str = DEFAULT_PREPROCESS, device: str = "cpu", threads: int = 1) -> Preprocessor:
    """The strategy called `name`; `device` is where `fast` runs (the others use the CPU);
    `threads`: CPU threads one frame may use (`exact` uses two at most; the others ignore it)."""
    try:
        factory = PREPROCESSORS[name]
    except KeyError:
        raise ValueError(f"unknown preprocessing {name!r}; choose one of {sorted(PREPROCESSORS)}") from None
    return factory(device, threads)


def prepare_frame(frame: RGBD, config: ProcessingConfig, method: str = DEFAULT_PREPROCESS) -> Cloud:
    return make_preprocessor(method).frame(frame, config)


def prepare_array(points: np.ndarray, config: ProcessingConfig, method: str = DEFAULT_PREPROCESS) -> Cloud:
    return make_preprocessor(method).points(points, config)
