"""What rise-load's progress display says (protocol/status_line.py draws it)."""

from __future__ import annotations

from .config import LoadConfig
from .connect import Target
from .report import RunResult, robots_label
from .runner import LiveStats, RunPlan


def describe(plan: RunPlan, live: LiveStats) -> str:
    """`[2 robots @ 5 Hz] measuring 3.1/10 s | sent 31 ok 25 in flight 4 | overloaded 2 | p50 512 p99 933 ms`"""
    if live.elapsed_s < plan.warmup_s:
        phase = f"warm-up {live.elapsed_s:4.1f}/{plan.warmup_s:g} s"
    elif live.elapsed_s < plan.total_s:
        phase = f"measuring {live.elapsed_s - plan.warmup_s:4.1f}/{plan.duration_s:g} s"
    else:
        phase = "waiting for the last replies"
    parts = [
        f"[{robots_label(plan.robots)} @ {plan.hz:g} Hz] {phase}",
        f"sent {live.sent} ok {live.ok} in flight {live.in_flight}",
    ]
    if live.errors:
        parts.append(" ".join(f"{code} {n}" for code, n in sorted(live.errors.items())))
    if live.recent_p50_ms is not None:
        parts.append(f"p50 {live.recent_p50_ms:.0f} p99 {live.recent_p99_ms:.0f} ms")
    return " | ".join(parts)


def header_line(config: LoadConfig, target: Target, frames: int) -> str:
    m = target.metadata
    where = f"{target.address} ({target.prefix})" if target.prefix else target.address
    model = f"{m.model_name} {m.model_id[:12]}{' (untrained)' if m.untrained else ''}"
    return (
        f"rise-load: {config.transport} {where}, model {model}; {config.hz:g} Hz per robot, "
        f"{config.duration:g} s measured after {config.warmup:g} s warm-up, {frames} frames"
    )


def run_line(r: RunResult) -> str:
    lat = r.latency_ms
    latency = f"p50 {lat.p50:.0f} p99 {lat.p99:.0f} ms" if lat else "no ok reply"
    return (
        f"[{robots_label(r.robots)} @ {r.hz:g} Hz] done: sent {r.sent} ok {r.ok} "
        f"errors {r.sent - r.ok} (refused {r.refused}) misses {r.deadline_misses} | {latency} | "
        f"goodput {r.goodput_hz:.1f}/s"
    )
