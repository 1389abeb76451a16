"""What the engine has learnt about its own speed: batch run time per batch size, preparation time.

Each estimate is an exponentially weighted mean with an exponentially weighted mean absolute
deviation; predictions use mean + DEVIATIONS x deviation, so a noisy machine is planned for
by its slow runs rather than its typical ones. A batch size never run yet is interpolated (or
extrapolated linearly) from the sizes that were, so one warm-up of batch 1 and 2 is enough
to start.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

WEIGHT = 0.2  # of the newest observation: the estimate follows a machine whose load changes
DEVIATIONS = 2.0


@dataclass
class _Estimate:
    mean: float
    deviation: float = 0.0
    fastest: float = field(init=False)

    def __post_init__(self) -> None:
        self.fastest = self.mean

    def add(self, value: float) -> None:
        self.deviation += WEIGHT * (abs(value - self.mean) - self.deviation)
        self.mean += WEIGHT * (value - self.mean)
        self.fastest = min(self.fastest, value)

    @property
    def margin(self) -> float:
        """How much slower than a typical run the plan allows for."""
        return DEVIATIONS * self.deviation

    @property
    def planned(self) -> float:
        return self.mean + self.margin


class ServiceTimes:
    """Thread-safe; seconds throughout."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._batch: dict[int, _Estimate] = {}
        self._exclusive: dict[int, _Estimate] = {}  # runs the pipeline made faster (kept apart)
        self._prepare: _Estimate | None = None

    def observe_batch(self, size: int, seconds: float, exclusive: bool = False) -> None:
        """exclusive: a run faster than a shared one would be; it only counts for fastest_answer."""
        with self._lock:
            table = self._exclusive if exclusive else self._batch
            known = table.get(size)
            if known is None:
                table[size] = _Estimate(seconds)
            else:
                known.add(seconds)

    def observe_prepare(self, seconds: float) -> None:
        with self._lock:
            if self._prepare is None:
                self._prepare = _Estimate(seconds)
            else:
                self._prepare.add(seconds)

    @property
    def known(self) -> bool:
        with self._lock:
            return bool(self._batch)

    def prepare(self) -> float:
        """Planned seconds to decode and preprocess one frame (0 until one was measured)."""
        with self._lock:
            return self._prepare.planned if self._prepare is not None else 0.0

    def fastest_answer(self) -> float:
        """The quickest a lone request was ever prepared and run (0 until measured): a budget
        shorter than this could not be met even by an idle server on its best day."""
        with self._lock:
            prepare = self._prepare.fastest if self._prepare is not None else 0.0
            runs = [*self._batch.values(), *self._exclusive.values()]
            single = min((e.fastest for e in runs), default=0.0)
            return prepare + single

    def batch(self, size: int) -> float:
        """Planned seconds to run a batch of `size` (0 until any batch was measured)."""
        with self._lock:
            return _planned(self._batch, size)

    def spread(self, size: int) -> float:
        """The margin batch(size) plans above a typical run of that size (0 until it was run)."""
        with self._lock:
            known = self._batch.get(size)
            return known.margin if known is not None else 0.0

    def table(self, largest: int) -> list[float]:
        """batch(b) for b = 0..largest in one lock (index 0 is 0), for a planner's inner loop."""
        with self._lock:
            return [0.0] + [_planned(self._batch, b) for b in range(1, largest + 1)]


def _planned(batch: dict[int, _Estimate], size: int) -> float:
    if not batch:
        return 0.0
    if size in batch:
        return batch[size].planned
    below = max((b for b in batch if b < size), default=None)
    above = min((b for b in batch if b > size), default=None)
    if below is not None and above is not None:
        lo, hi = batch[below].planned, batch[above].planned
        return lo + (hi - lo) * (size - below) / (above - below)
    if below is None:  # smaller than anything run: no faster than the smallest run
        assert above is not None
        return batch[above].planned
    # larger than anything run: continue the slope of the two largest sizes (proportional with one)
    sizes = sorted(batch)
    top = batch[sizes[-1]].planned
    if len(sizes) >= 2:
        prev = batch[sizes[-2]].planned
        slope = max((top - prev) / (sizes[-1] - sizes[-2]), 0.0)
    else:
        slope = top / sizes[-1]
    return top + slope * (size - sizes[-1])
