"""Draw a `ViewScene` as one PNG: three projections per frame, and a side panel with the numbers.

matplotlib with the Agg backend (no display needed), imported when a view is drawn, not when
this module is imported: rise-view --help and the server start stay fast.
"""

from __future__ import annotations

import io
import textwrap
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..protocol.rotation import rot6d_to_matrix
from .view_scene import ViewScene

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["render_png"]

AXIS_EVERY = 5  # gripper axes on every 5th step of the chunk
AXIS_LENGTH_M = 0.03
AXIS_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")  # x, y, z: red, green, blue
BOX_COLOUR, CELL_COLOUR, RAW_COLOUR = "#1f4e9c", "#ff7f0e", "#7f7f7f"
_BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


@dataclass(frozen=True)
class _Projection:
    title: str
    axes: tuple[int, int]  # which coordinates go right and up
    signs: tuple[int, int]
    labels: tuple[str, str]


# camera frame: x right, y down, z forward (the optical axis)
CAMERA_VIEWS = (
    _Projection("camera frame, top (from above)", (0, 2), (1, 1), ("x (m)", "z, depth (m)")),
    _Projection("camera frame, front (as the camera sees)", (0, 1), (1, -1), ("x (m)", "-y (m)")),
    _Projection("camera frame, side", (2, 1), (1, -1), ("z, depth (m)", "-y (m)")),
)
BASE_VIEWS = (
    _Projection("robot base frame, top", (0, 1), (1, 1), ("x (m)", "y (m)")),
    _Projection("robot base frame, front", (1, 2), (-1, 1), ("-y (m)", "z (m)")),
    _Projection("robot base frame, side", (0, 2), (1, 1), ("x (m)", "z (m)")),
)


def render_png(scene: ViewScene, dpi: int = 90) -> bytes:
    """The view as PNG bytes."""
    try:
        import matplotlib
    except ImportError as exc:
        raise RuntimeError(f"drawing a view needs matplotlib ({exc}): pip install 'rise-serve[server]'") from exc

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # a Figure without pyplot: no global state, thread-safe enough

    rows = 1 if scene.base_from_camera is None else 2
    figure = Figure(figsize=(19, 6.3 * rows + 0.6), dpi=dpi, layout="constrained")
    grid = figure.add_gridspec(rows, 4, width_ratios=(1, 1, 1, 1.05))
    frames = [(CAMERA_VIEWS, np.eye(4))]
    if scene.base_from_camera is not None:
        frames.append((BASE_VIEWS, scene.base_from_camera))
    for row, (views, transform) in enumerate(frames):
        for column, view in enumerate(views):
            _draw_projection(figure.add_subplot(grid[row, column]), scene, view, transform, legend=row == column == 0)
    _draw_panel(figure, grid[:, 3], scene, rows)
    title = "rise-view: what the policy sees" + (f" - {scene.title}" if scene.title else "")
    # parse_math off wherever a peer's text goes (ids, model ids, warnings): "$" would start mathtext
    figure.suptitle(title, fontsize=14, fontweight="bold", parse_math=False)
    out = io.BytesIO()
    figure.savefig(out, format="png", dpi=dpi)
    return out.getvalue()


def _apply(transform: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ transform[:3, :3].T + transform[:3, 3]


def _draw_projection(ax: Axes, scene: ViewScene, view: _Projection, transform: np.ndarray, legend: bool) -> None:
    (h, v), (sh, sv) = view.axes, view.signs

    def project(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        moved = _apply(transform, np.asarray(xyz, dtype=np.float64).reshape(-1, 3))
        return sh * moved[:, h], sv * moved[:, v]

    ax.scatter(*project(scene.raw_xyz), s=0.3, c=RAW_COLOUR, alpha=0.08, linewidths=0)
    ax.scatter(*project(scene.cloud_xyz), s=1.5, c=scene.cloud_rgb / 255.0, linewidths=0)
    corners = np.array(
        [[(scene.workspace_max if (i >> k) & 1 else scene.workspace_min)[k] for k in range(3)] for i in range(8)]
    )
    bh, bv = project(corners)
    for a, b in _BOX_EDGES:
        ax.plot([bh[a], bh[b]], [bv[a], bv[b]], "--", color=BOX_COLOUR, lw=1.2)
    if len(scene.cells) and np.array_equal(transform, np.eye(4)):
        _draw_cells(ax, scene, h, v, sh, sv)
    _draw_trajectory(ax, scene, project, transform)
    _draw_frame_axes(ax, project, np.eye(4), "camera", 0.08)
    if not np.array_equal(transform, np.eye(4)):
        _draw_frame_axes(ax, lambda xyz: _project_raw(xyz, h, v, sh, sv), np.eye(4), "base", 0.15)
    ax.set_title(view.title, fontsize=11)
    ax.set_xlabel(view.labels[0])
    ax.set_ylabel(view.labels[1])
    ax.set_aspect("equal", adjustable="box")
    lo, hi = _limits(np.concatenate([np.stack([bh, bv], 1), np.stack(project(scene.actions[:, :3]), 1)]))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.grid(alpha=0.25)
    if legend:
        ax.legend(handles=_legend_handles(scene), loc="upper left", fontsize=8, framealpha=0.85)


def _legend_handles(scene: ViewScene) -> list[Any]:
    from matplotlib.lines import Line2D

    def dot(colour: str, label: str, size: float = 5, alpha: float = 1.0) -> Line2D:
        return Line2D([], [], ls="", marker="o", ms=size, color=colour, alpha=alpha, label=label)

    return [
        dot(RAW_COLOUR, "back-projected cloud (all points)", alpha=0.5),
        dot("#b07040", f"encoder input, true colours ({len(scene.cloud_xyz):,} voxels)"),
        Line2D([], [], ls="--", color=BOX_COLOUR, label="workspace crop box"),
        Line2D(
            [], [], ls="", marker="s", ms=8, mfc="none", color=CELL_COLOUR, label=f"token cells ({len(scene.cells)})"
        ),
        Line2D(
            [],
            [],
            ls="-",
            marker="o",
            ms=4,
            color="black",
            mfc="#f0a000",
            label="trajectory, dark = first step, ring = step 0",
        ),
    ]


def _project_raw(xyz: np.ndarray, h: int, v: int, sh: int, sv: int) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    return sh * xyz[:, h], sv * xyz[:, v]


def _limits(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = 0.08 * (hi - lo).max()
    return lo - pad, hi + pad


def _draw_cells(ax: Axes, scene: ViewScene, h: int, v: int, sh: int, sv: int) -> None:
    from matplotlib.collections import PolyCollection

    size = scene.cell_size
    cells = np.unique(scene.cells[:, [h, v]], axis=0) * size  # cells behind each other draw once
    squares = []
    for x, y in cells:
        xs = sh * np.array([x, x + size, x + size, x])
        ys = sv * np.array([y, y, y + size, y + size])
        squares.append(np.stack([xs, ys], axis=1))
    ax.add_collection(PolyCollection(squares, facecolors="none", edgecolors=CELL_COLOUR, linewidths=1.0))


def _draw_trajectory(ax: Axes, scene: ViewScene, project: Any, transform: np.ndarray) -> None:
    if not len(scene.actions):
        return
    positions = scene.actions[:, :3]
    rotations = rot6d_to_matrix(scene.actions[:, 3:9])  # rows are the rotation matrix's rows
    ph, pv = project(positions)
    ax.plot(ph, pv, "-", color="black", lw=1.0, alpha=0.7)
    ax.scatter(ph, pv, c=np.arange(len(ph)), cmap="plasma", s=22, zorder=5)
    ax.scatter(ph[:1], pv[:1], s=90, facecolors="none", edgecolors="black", zorder=6)
    for step in range(0, len(positions), AXIS_EVERY):
        for axis in range(3):
            tip = positions[step] + AXIS_LENGTH_M * rotations[step][:, axis]  # columns: the gripper's axes
            (x0, x1), (y0, y1) = project(np.stack([positions[step], tip]))
            ax.plot([x0, x1], [y0, y1], color=AXIS_COLOURS[axis], lw=1.6, zorder=7)


def _draw_frame_axes(ax: Axes, project: Any, frame: np.ndarray, name: str, length: float) -> None:
    origin = frame[:3, 3]
    for axis in range(3):
        (x0, x1), (y0, y1) = project(np.stack([origin, origin + length * frame[:3, axis]]))
        ax.plot([x0, x1], [y0, y1], color=AXIS_COLOURS[axis], lw=2.5, alpha=0.8, zorder=4)
    (x0,), (y0,) = project(origin)
    ax.annotate(name, (x0, y0), textcoords="offset points", xytext=(4, -10), fontsize=8)


def _draw_panel(figure: Any, slot: Any, scene: ViewScene, rows: int) -> None:
    panel = figure.add_subfigure(slot)
    text_ax, width_ax = panel.subplots(2, 1, height_ratios=(3.2 * rows, 1))
    text_ax.axis("off")
    d = scene.diagnostics
    lines = []
    if scene.origin:  # drawn from a server's reply: say whose
        lines.append(("computed by a live server", "bold", "#1f4e9c"))
        for label, value in scene.origin:
            for n, part in enumerate(textwrap.wrap(value, 29) or [""]):
                lines.append((f"{label if n == 0 else '':<20} {part}", "normal", "#1f4e9c"))
        lines.append(("", "normal", "black"))
    lines.append(("numbers", "bold", "black"))
    for label, value in _numbers(scene):
        lines.append((f"{label:<20} {value}", "normal", "black"))
    lines.append(("", "normal", "black"))
    lines.append((f"warnings ({len(d.warnings)})", "bold", "black"))
    if not d.warnings:
        lines.append(("none: the input looks plausible", "normal", "#2ca02c"))
    for warning in d.warnings:
        wrapped = textwrap.wrap(f"{warning.code}: {warning.message}", 50)
        for n, line in enumerate(wrapped):
            lines.append((("* " if n == 0 else "  ") + line, "normal", "#c00000"))
    y = 0.99
    step = min(0.038 / rows, 0.95 / (len(lines) + 3))  # the same line height in one or two rows, unless crowded
    for text, weight, colour in lines:
        text_ax.text(
            0.0, y, text, family="monospace", fontsize=9, weight=weight, color=colour, va="top", parse_math=False
        )
        y -= step
    legend = (
        f"gripper axes every {AXIS_EVERY} steps: x red, y green, z blue\n"
        f"({AXIS_LENGTH_M * 100:.0f} cm long); the frames' axes likewise"
    )
    text_ax.text(0.0, max(y - 0.02, 0.0), legend, fontsize=8.5, va="top", color="#444444")
    steps = np.arange(len(scene.actions))
    if not len(steps):
        width_ax.text(
            0.5,
            0.5,
            "no actions: the model did not run",
            ha="center",
            va="center",
            color="#c00000",
            transform=width_ax.transAxes,
        )
        width_ax.set_xticks([])
        width_ax.set_yticks([])
    width_ax.plot(steps, scene.actions[:, 9] * 1e3, "o-", ms=3, color="black")
    width_ax.set_title("gripper width over the chunk", fontsize=10)
    width_ax.set_xlabel("step")
    width_ax.set_ylabel("mm")
    width_ax.grid(alpha=0.3)


def _numbers(scene: ViewScene) -> list[tuple[str, str]]:
    d = scene.diagnostics
    rows: list[tuple[str, str]] = []
    if d.pixels is not None and d.pixels_with_depth is not None:
        rows.append(("pixels with depth", f"{d.pixels_with_depth:,} ({100 * (d.depth_coverage or 0):.1f} %)"))
    if d.depth_median_m is not None:
        rows.append(("depth median", f"{d.depth_median_m:.3f} m"))
        rows.append(("depth range", f"{d.depth_min_m:.3f} - {d.depth_max_m:.3f} m"))
    rows.append(("points", f"{d.points:,}"))
    rows.append(("points in workspace", f"{d.points_in_workspace:,} ({100 * d.workspace_fraction:.1f} %)"))
    rows.append(("voxels (encoder in)", f"{d.voxels:,}" if d.voxels is not None else "-"))
    rows.append(("token cells", f"{len(scene.cells):,} ({scene.cell_size * 100:.0f} cm)"))
    rows.append(("tokens kept", f"{d.tokens}" if d.tokens is not None else "-"))
    lo, hi = scene.workspace_min, scene.workspace_max
    rows.append(("workspace min", "(" + ", ".join(f"{v:.2f}" for v in lo) + ") m"))
    rows.append(("workspace max", "(" + ", ".join(f"{v:.2f}" for v in hi) + ") m"))
    if not len(scene.actions):
        return rows
    first, last = scene.actions[0], scene.actions[-1]
    rows.append(("first action xyz", "(" + ", ".join(f"{v:.3f}" for v in first[:3]) + ") m"))
    rows.append(("last action xyz", "(" + ", ".join(f"{v:.3f}" for v in last[:3]) + ") m"))
    rows.append(("gripper width", f"{scene.actions[:, 9].min() * 1e3:.1f} - {scene.actions[:, 9].max() * 1e3:.1f} mm"))
    return rows
