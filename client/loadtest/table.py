"""The summary tables rise-load prints when it is done."""

from __future__ import annotations

from collections.abc import Sequence

from .report import STAGES, RunResult

_TABLE_STAGES = (*STAGES, "server_total", "transport")


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def _rows(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def results_table(results: Sequence[RunResult]) -> str:
    """Goodput, refusals and the latency of answered requests, each in its own columns."""
    header = (
        "robots",
        "offered/s",
        "goodput/s",
        "capacity/s",
        "sent",
        "ok",
        "refused",
        "refusal p99 ms",
        "other errors",
        "misses",
        "p50 ms",
        "p90 ms",
        "p99 ms",
        "max ms",
    )
    rows = []
    for r in results:
        lat = r.latency_ms
        others = ", ".join(f"{code} {n}" for code, n in r.errors.items() if code != "overloaded") or "0"
        rows.append(
            (
                str(r.robots),
                f"{r.offered_rate_hz:.1f}",
                f"{r.goodput_hz:.2f}",
                "-" if r.capacity_hz is None else f"{r.capacity_hz:.2f}",
                str(r.sent),
                str(r.ok),
                str(r.refused),
                _ms(r.refusal_ms.p99 if r.refusal_ms else None),
                others,
                str(r.deadline_misses),
                *(_ms(getattr(lat, q) if lat else None) for q in ("p50", "p90", "p99", "max")),
            )
        )
    return _rows(header, rows)


def stages_table(results: Sequence[RunResult]) -> str:
    """Mean milliseconds per server stage over ok replies, plus the mean batch size."""
    header = ("robots", *_TABLE_STAGES, "batch")
    rows = []
    for r in results:
        means = [_ms(r.stages_ms[s].mean) if s in r.stages_ms else "-" for s in _TABLE_STAGES]
        rows.append((str(r.robots), *means, f"{r.batch_size.mean:.1f}" if r.batch_size else "-"))
    return _rows(header, rows)
