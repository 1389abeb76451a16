"""Latency statistics: nearest-rank percentiles and a small distribution summary.

Nearest rank (the smallest sample with at least q % of the samples at or below it) always
reports a latency that really happened, and p100 is the maximum; interpolating methods
invent values between samples, which misleads at the tail with few samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

QUANTILES = (50.0, 90.0, 99.0)


def percentile(ordered: Sequence[float], q: float) -> float:
    """Nearest-rank percentile of already sorted, non-empty samples; q in [0, 100]."""
    if not ordered:
        raise ValueError("percentile of no samples")
    if not 0 <= q <= 100:
        raise ValueError(f"q must be in [0, 100], got {q}")
    rank = max(1, math.ceil(q * len(ordered) / 100))  # q * n first: exact for whole-number q
    return float(ordered[rank - 1])


@dataclass(frozen=True)
class Distribution:
    """Summary of one quantity over a run, in the quantity's unit (milliseconds for times)."""

    count: int
    mean: float
    p50: float
    p90: float
    p99: float
    max: float

    @staticmethod
    def of(values: Sequence[float]) -> Distribution | None:
        """None for no samples: a percentile of nothing is not zero."""
        if not values:
            return None
        ordered = sorted(values)
        p50, p90, p99 = (percentile(ordered, q) for q in QUANTILES)
        return Distribution(
            count=len(ordered), mean=math.fsum(ordered) / len(ordered), p50=p50, p90=p90, p99=p99, max=ordered[-1]
        )
