"""Top views of closed-loop episodes: the gripper's path over the table and the red block."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .episode import EpisodeResult


def plot_mode(
    path: Path, mode: str, panels: Mapping[str, Sequence[EpisodeResult]], block_size: float, max_paths: int = 12
) -> Path:
    """One figure per ensembling mode, one panel per condition (e.g. injected latency).

    Base frame seen from above: x (away from the robot) up, y (robot's left) to the left.
    Green paths succeeded, red ones did not; squares are the red block where it started.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 4.6), sharex=True, sharey=True, squeeze=False)
    for ax, (title, episodes) in zip(axes[0], panels.items(), strict=True):
        shown = list(episodes)[:max_paths]
        for episode in shown:
            colour = "tab:green" if episode.success else "tab:red"
            if len(episode.path):
                ax.plot(episode.path[:, 1], episode.path[:, 0], color=colour, lw=1.2, alpha=0.8)
                ax.plot(episode.path[0, 1], episode.path[0, 0], "o", color="0.3", ms=3)
            ax.add_patch(_square(episode.block_start, episode.block_yaw, block_size, colour))
        wins = sum(e.success for e in episodes)
        ax.set_title(f"{title}: {wins}/{len(episodes)} lifted", fontsize=10)
        ax.set_xlim(0.32, -0.32)  # y to the left, as seen from behind the robot
        ax.set_ylim(0.30, 0.72)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("y (m, base)")
    axes[0][0].set_ylabel("x (m, base)")
    fig.suptitle(f"ensembling '{mode}': gripper paths (top view), first {max_paths} episodes per panel", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _square(centre: np.ndarray, yaw: float, size: float, colour: str):
    from matplotlib.patches import Polygon

    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * size / 2
    xy = corners @ np.array([[c, s], [-s, c]]) + centre[:2]
    return Polygon(xy[:, ::-1], closed=True, facecolor="none", edgecolor=colour, lw=1.5)
