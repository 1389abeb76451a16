"""Per-frame input diagnostics: the numbers a person checks first when a policy misbehaves.

Pure numpy over the frame (or raw cloud) and the processing constants, cheap enough for every
request (a few vectorised passes over the depth image). The warnings name the usual causes: a
depth scale off by 1000, a workspace / extrinsic / normalisation preset that does not match
the camera, intrinsics of another resolution. (Colour and depth of different sizes cannot reach
this point: `RGBD` refuses them, and nothing on our path resizes an image.)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from ..protocol.diagnostics import Diagnostics, InputWarning, WarningCode
from ..protocol.frames import RGBD
from .backproject import valid_depth_units
from .config import ProcessingConfig

__all__ = ["FEW_TOKENS", "MIN_WORKSPACE_FRACTION", "add_model_counts", "few_tokens_below", "measure_input"]

MIN_WORKSPACE_FRACTION = 0.01
FEW_TOKENS = 5  # below this the transformer reads out almost nothing
DEPTH_MEDIAN_RANGE_M = (0.05, 10.0)
PRINCIPAL_POINT_SLACK = 0.25  # of the image size, from the centre


def measure_input(frame: RGBD | np.ndarray, processing: ProcessingConfig) -> Diagnostics:
    """The input's numbers and warnings, before the model runs (voxels and tokens unset)."""
    if isinstance(frame, np.ndarray):
        xyz = frame[:, :3]
        inside = _in_box(xyz[:, 0], xyz[:, 1], xyz[:, 2], processing)
        return _with_input_warnings(Diagnostics(points=len(frame), points_in_workspace=int(inside.sum())), None)
    # one histogram of the uint16 depth values gives the counts, the range and the exact median
    counts = np.bincount(frame.depth.ravel(), minlength=1 << 16)
    counts[0] = 0  # no measurement
    with_depth = int(counts.sum())
    low, high = valid_depth_units(frame.depth_scale, processing.depth_trunc)  # what back-projection keeps
    stats: dict[str, Any] = {"depth_median_m": None, "depth_min_m": None, "depth_max_m": None}
    if with_depth:
        present = np.flatnonzero(counts)
        cumulative = np.cumsum(counts)
        lower, upper = (np.searchsorted(cumulative, k, side="right") for k in ((with_depth - 1) // 2, with_depth // 2))
        stats = {
            "depth_median_m": float((lower + upper) / 2 * frame.depth_scale),  # np.median's midpoint for even counts
            "depth_min_m": float(present[0] * frame.depth_scale),
            "depth_max_m": float(present[-1] * frame.depth_scale),
        }
    diagnostics = Diagnostics(
        points=int(counts[low : high + 1].sum()) if low <= high else 0,
        points_in_workspace=_pixels_in_workspace(frame, (low, high), processing),
        pixels=int(frame.depth.size),
        pixels_with_depth=with_depth,
        **stats,
    )
    return _with_input_warnings(diagnostics, frame)


def few_tokens_below(training: Mapping[str, Any] | None) -> int:
    """The token count below which a frame warns `few_tokens` for a model.

    FEW_TOKENS in general; lower for a model trained on frames that gave fewer (a small
    workspace crop around a few objects, like the simulated tabletop's): it reads those fine.
    `training` is the model's training record (rise-config.json's info, the bundle's).
    """
    seen = ((training or {}).get("tokens_per_sample") or {}).get("min")
    return min(FEW_TOKENS, seen) if isinstance(seen, int) and seen >= 1 else FEW_TOKENS


def add_model_counts(
    diagnostics: Diagnostics, voxels: int, tokens: int | None, few_tokens: int = FEW_TOKENS
) -> Diagnostics:
    """Add what preprocessing and the encoder produced (tokens None: the model did not run).

    `few_tokens`: warn below this many tokens (`few_tokens_below` of the model's training record).
    """
    warnings = list(diagnostics.warnings)
    if tokens is not None and tokens < few_tokens and WarningCode.FEW_POINTS_IN_WORKSPACE not in diagnostics.codes:
        warnings.append(
            InputWarning(
                WarningCode.FEW_TOKENS.value,
                f"the encoder made only {tokens} tokens from {voxels} voxels (fewer than {few_tokens}): the scene "
                "barely overlaps the workspace box, or the depth scale or camera intrinsics are wrong",
            )
        )
    return replace(diagnostics, voxels=voxels, tokens=tokens, warnings=tuple(warnings))


def _pixels_in_workspace(frame: RGBD, kept: tuple[int, int], processing: ProcessingConfig) -> int:
    """Kept pixels whose point lies in the box, as a depth-unit interval per pixel.

    x = (u - cx) / fx * z is inside [x0, x1] for z in an interval that depends on the column
    only, and likewise y on the row; so a pixel is inside when its depth lies between the larger
    of its row's and column's lower bounds and the smaller of their upper bounds (exact up to
    rounding at the box's faces), which costs a few integer passes over the image.
    """
    k, scale = frame.intrinsics, frame.depth_scale
    (x0, y0, z0), (x1, y1, z1) = processing.workspace_min, processing.workspace_max
    column_lo, column_hi = _depth_interval((np.arange(frame.width) - k.cx) / k.fx, x0, x1)
    row_lo, row_hi = _depth_interval((np.arange(frame.height) - k.cy) / k.fy, y0, y1)
    top = 1 << 16

    def units_at_least(metres: np.ndarray) -> np.ndarray:
        return np.clip(np.ceil(np.maximum(metres, z0) / scale), max(kept[0], 0), top).astype(np.int32)

    def units_at_most(metres: np.ndarray) -> np.ndarray:
        return np.clip(np.floor(np.minimum(metres, z1) / scale), -1, kept[1]).astype(np.int32)

    lo = np.maximum(units_at_least(row_lo)[:, None], units_at_least(column_lo)[None, :])
    hi = np.minimum(units_at_most(row_hi)[:, None], units_at_most(column_hi)[None, :])
    depth = frame.depth
    return int(np.count_nonzero((depth >= lo) & (depth <= hi)))


def _depth_interval(slope: np.ndarray, low: float, high: float) -> tuple[np.ndarray, np.ndarray]:
    """For each slope a, the depths z > 0 with low <= a * z <= high, as [lo, hi] (empty: lo > hi)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = low / slope, high / slope
    positive, negative = slope > 0, slope < 0
    zero_inside = low <= 0 <= high
    lo = np.where(positive, a, np.where(negative, b, 0.0 if zero_inside else np.inf))
    hi = np.where(positive, b, np.where(negative, a, np.inf if zero_inside else -np.inf))
    return lo, hi


def _in_box(x: np.ndarray, y: np.ndarray, z: np.ndarray, processing: ProcessingConfig) -> np.ndarray:
    (x0, y0, z0), (x1, y1, z1) = processing.workspace_min, processing.workspace_max
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)


def _with_input_warnings(d: Diagnostics, frame: RGBD | None) -> Diagnostics:
    warnings: list[InputWarning] = []
    if frame is not None and not d.pixels_with_depth:
        warnings.append(
            InputWarning(WarningCode.NO_DEPTH.value, "no pixel has a depth value: is the depth stream running?")
        )
    median = d.depth_median_m
    if median is not None and not DEPTH_MEDIAN_RANGE_M[0] <= median <= DEPTH_MEDIAN_RANGE_M[1]:
        hint = "send depth_scale 0.001 for millimetre depth" if median > 10 else "check depth_scale"
        warnings.append(
            InputWarning(
                WarningCode.DEPTH_SCALE.value,
                f"the depth median is {median:.4g} m (expected {DEPTH_MEDIAN_RANGE_M[0]}-{DEPTH_MEDIAN_RANGE_M[1]} m): "
                f"the depth scale is likely wrong; {hint}",
            )
        )
    if d.points and d.workspace_fraction < MIN_WORKSPACE_FRACTION:
        warnings.append(
            InputWarning(
                WarningCode.FEW_POINTS_IN_WORKSPACE.value,
                f"only {d.points_in_workspace} of {d.points} points ({100 * d.workspace_fraction:.2g} %) lie in the "
                "workspace box: the workspace preset, the camera extrinsic or the normalisation preset likely "
                "does not match this camera (the box is in the camera frame)",
            )
        )
    if frame is not None:
        k, w, h = frame.intrinsics, frame.width, frame.height
        if abs(k.cx - w / 2) > PRINCIPAL_POINT_SLACK * w or abs(k.cy - h / 2) > PRINCIPAL_POINT_SLACK * h:
            warnings.append(
                InputWarning(
                    WarningCode.INTRINSICS_SIZE.value,
                    f"the principal point ({k.cx:.0f}, {k.cy:.0f}) px is far from the centre of the {w}x{h} image: "
                    "the intrinsics are likely for another resolution; use the colour stream's intrinsics at the "
                    "streamed size",
                )
            )
    return replace(d, warnings=tuple(warnings))
