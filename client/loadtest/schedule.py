"""Open-loop send schedules: when each simulated robot means to send, fixed before the run.

A robot's k-th request is due at phase + k * period seconds after the run starts, whatever
happened to its earlier requests. Replies never move the schedule, so a slow server cannot
slow the load down and hide its own latency (coordinated omission); latency is measured
from these intended times, so a send that leaves late still counts its lateness.

Phases are random in [0, period) so robots do not all fire at the same instant, as real
robots started by hand would not; the seed makes a run repeatable.
"""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class Schedule:
    robot: int
    period_s: float
    phase_s: float  # the first send, seconds after the run's start; in [0, period)

    def __post_init__(self) -> None:
        if self.period_s <= 0 or not 0 <= self.phase_s < self.period_s:
            raise ValueError(f"need period > 0 and 0 <= phase < period, got {self.period_s}, {self.phase_s}")

    def intended(self, seq: int) -> float:
        """Seconds after the run's start at which request `seq` is due."""
        return self.phase_s + seq * self.period_s

    def count_before(self, t: float) -> int:
        """How many requests are due before `t` seconds (intended time < t)."""
        return max(0, math.ceil((t - self.phase_s) / self.period_s))


@dataclass(frozen=True)
class Due:
    """One planned request."""

    time: float  # intended send, seconds after the run's start
    robot: int
    seq: int


def make_schedules(robots: int, hz: float, seed: int = 0) -> list[Schedule]:
    rng = random.Random(seed)
    period = 1.0 / hz
    return [Schedule(robot=r, period_s=period, phase_s=rng.random() * period) for r in range(robots)]


def merged(schedules: list[Schedule], until: float) -> Iterator[Due]:
    """Every request due before `until`, across robots, in time order."""
    heap = [(s.intended(0), s.robot, 0) for s in schedules if s.intended(0) < until]
    heapq.heapify(heap)
    by_robot = {s.robot: s for s in schedules}
    while heap:
        time, robot, seq = heapq.heappop(heap)
        yield Due(time, robot, seq)
        following = by_robot[robot].intended(seq + 1)
        if following < until:
            heapq.heappush(heap, (following, robot, seq + 1))
