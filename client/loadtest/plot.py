"""The latency plot: latency over time per robot count (one colour per robot) and the latency CDFs.

matplotlib is the optional `load` extra and is imported only here, only when a plot is asked
for. Figures are drawn with matplotlib's object API (Figure + the Agg renderer), not pyplot:
no global figure state, no display backend.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

from .report import RunResult, robots_label
from .samples import OK, Sample

INSTALL_HINT = 'pip install "rise-serve[load]"'
_ERROR_MARKERS = ("x", "v", "+", "s", "D")


class PlotUnavailable(ImportError):
    """matplotlib is not installed."""


def require_matplotlib() -> None:
    """Fail before a long run, not after it."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:
        raise PlotUnavailable(f"--plot needs matplotlib, which is not installed: {INSTALL_HINT}") from exc


def plot_runs(runs: Sequence[tuple[RunResult, Sequence[Sample]]], path: Path, title: str) -> None:
    require_matplotlib()
    import matplotlib
    from matplotlib.figure import Figure

    columns = len(runs)
    fig = Figure(figsize=(max(8.0, 4.0 * columns), 8.0), layout="constrained")
    grid = fig.add_gridspec(2, columns)
    fig.suptitle(title)
    colours = matplotlib.colormaps["tab10"]
    top = [fig.add_subplot(grid[0, i]) for i in range(columns)]
    for axis, (result, samples) in zip(top, runs, strict=True):
        _timeline(axis, result, samples, colours)
    for axis in top[1:]:
        axis.sharey(top[0])
    _cdfs(fig.add_subplot(grid[1, :]), runs)
    fig.savefig(path, format="png", dpi=110)


def _timeline(axis, result: RunResult, samples: Sequence[Sample], colours) -> None:
    if result.warmup_s > 0:
        axis.axvspan(0, result.warmup_s, color="0.9", label="warm-up (not counted)")
    for robot in range(result.robots):
        ok = [s for s in samples if s.robot == robot and s.outcome == OK]
        axis.scatter(
            [s.intended for s in ok],
            [s.latency_ms for s in ok],
            s=10,
            color=colours(robot % 10),
            label=f"robot {robot}" if result.robots <= 8 else None,
        )
    # Errors too (y: how long their answer took), one marker per code: a timeout and a refusal look different.
    codes = sorted({s.outcome for s in samples} - {OK})
    for code, marker in zip(codes, itertools.cycle(_ERROR_MARKERS), strict=False):
        failed = [s for s in samples if s.outcome == code]
        axis.scatter(
            [s.intended for s in failed],
            [s.latency_ms for s in failed],
            s=18,
            marker=marker,
            color="black",
            label=f"{code} ({len(failed)})",
        )
    axis.axhline(result.deadline_ms, color="red", linestyle="--", linewidth=1, label="deadline")
    axis.set_title(f"{robots_label(result.robots)} @ {result.hz:g} Hz")
    axis.set_xlabel("intended send time (s)")
    axis.set_ylabel("latency from intended send (ms)")
    axis.legend(fontsize="x-small", loc="best")


def _cdfs(axis, runs: Sequence[tuple[RunResult, Sequence[Sample]]]) -> None:
    for result, samples in runs:
        latencies = sorted(s.latency_ms for s in samples if s.outcome == OK and not s.warmup)
        if not latencies:
            continue
        # The empirical CDF, from 0 at the fastest reply to 1 at the slowest.
        xs = [latencies[0], *latencies]
        fractions = [0.0, *((i + 1) / len(latencies) for i in range(len(latencies)))]
        p = result.latency_ms
        label = (
            f"{robots_label(result.robots)}: p50 {p.p50:.0f} ms, p99 {p.p99:.0f} ms"
            if p
            else robots_label(result.robots)
        )
        axis.step(xs, fractions, where="post", label=label)
    if runs:
        axis.axvline(runs[0][0].deadline_ms, color="red", linestyle="--", linewidth=1, label="deadline")
    axis.set_xlabel("latency of ok replies, from intended send (ms)")
    axis.set_ylabel("fraction of ok replies")
    axis.set_ylim(0, 1.02)
    axis.grid(alpha=0.3)
    axis.set_title("latency distribution per robot count (measured window)")
    axis.legend(fontsize="small", loc="lower right")
