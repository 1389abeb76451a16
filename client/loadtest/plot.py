"""The load plot, per robot count: latency over time (one colour per robot), goodput and
refusals per second against the offered rate and the server's capacity (lines), and the
latency CDFs of answered requests.

matplotlib is the optional `load` extra and is imported only here, only when a plot is asked
for. Figures are drawn with matplotlib's object API (Figure + the Agg renderer), not pyplot:
no global figure state, no display backend.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

from ...protocol.wire import ErrorCode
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
    fig = Figure(figsize=(max(8.0, 4.0 * columns), 11.0), layout="constrained")
    grid = fig.add_gridspec(3, columns)
    fig.suptitle(title)
    colours = matplotlib.colormaps["tab10"]
    top = [fig.add_subplot(grid[0, i]) for i in range(columns)]
    for axis, (result, samples) in zip(top, runs, strict=True):
        _timeline(axis, result, samples, colours)
    for axis in top[1:]:
        axis.sharey(top[0])
    middle = [fig.add_subplot(grid[1, i]) for i in range(columns)]
    for axis, (result, samples) in zip(middle, runs, strict=True):
        _rates(axis, result, samples)
    for axis in middle[1:]:
        axis.sharey(middle[0])
    _cdfs(fig.add_subplot(grid[2, :]), runs)
    fig.savefig(path, format="png", dpi=110)


def _rates(axis, result: RunResult, samples: Sequence[Sample]) -> None:
    """Answered and refused requests per second (by intended send, 1 s bins) against the
    offered rate and the server's capacity."""
    end = result.warmup_s + result.duration_s
    bins = max(1, math.ceil(end))
    answered, refused = [0] * bins, [0] * bins
    for s in samples:
        slot = min(bins - 1, int(s.intended))
        if s.outcome == OK:
            answered[slot] += 1
        elif s.outcome == ErrorCode.OVERLOADED.value:
            refused[slot] += 1
    starts = list(range(bins))
    axis.step(starts, answered, where="post", color="tab:green", label=f"goodput (mean {result.goodput_hz:.2f}/s)")
    axis.step(starts, refused, where="post", color="tab:red", label=f"refused ({result.refused})")
    axis.axhline(result.offered_rate_hz, color="0.4", linestyle=":", label=f"offered {result.offered_rate_hz:g}/s")
    if result.capacity_hz is not None:
        axis.axhline(result.capacity_hz, color="tab:blue", linestyle="--",
                     label=f"capacity {result.capacity_hz:.2f}/s")  # fmt: skip
    if result.warmup_s > 0:
        axis.axvspan(0, result.warmup_s, color="0.9")
    axis.set_xlabel("intended send time (s)")
    axis.set_ylabel("requests per second")
    axis.set_ylim(bottom=0)
    axis.legend(fontsize="x-small", loc="best")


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
