"""How batches will form, as pure functions: the engine uses them to build its batches and to
predict, at a request's arrival, when it would be answered.

Every admitted request carries a promise, `due`: the time its reply is due by (its
`deadline_ms`, or the server's --max-wait-ms, after receipt). A batch takes waiting requests
in arrival order, but only while the batch, grown by one more, would still finish before
every member's promise: so admitting a request never makes an earlier one late, and what
admission predicts is what batching does.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

STARTING_RETRY_MS = 1000  # the hint while nothing can be planned: the model loads, or the server drains
_MAX_RETRY_MS = 60_000


@dataclass(frozen=True)
class Planned:
    """A waiting request as the planner sees it (times in seconds, one monotonic clock)."""

    ready_at: float  # when it is (or is expected to be) decoded and preprocessed
    due: float  # when its reply is promised by


def take_batch(start: float, ready: Sequence[Planned], batch_s: Sequence[float], max_batch: int) -> list[int]:
    """Indices of `ready` (all ready by `start`, in arrival order) that run together at `start`.

    The first always runs; each later one joins if the batch would still end before the due time
    of every member that can still be answered in time. A member late even alone (due before
    start + batch_s[1], after a run slower than planned) holds nobody back: it cannot be helped,
    and batches of one behind a late request would make every request after it late too.
    `batch_s[b]` is the planned run time of a batch of b.
    """
    if not ready:
        return []
    alone = start + batch_s[1]

    def binding(p: Planned) -> float:
        return p.due if p.due >= alone else math.inf

    chosen, earliest = [0], binding(ready[0])
    for i in range(1, len(ready)):
        if len(chosen) == max_batch:
            break
        due = min(earliest, binding(ready[i]))
        if start + batch_s[len(chosen) + 1] <= due:
            chosen.append(i)
            earliest = due
    return chosen


def finish_time(
    worker_free: float, waiting: Sequence[Planned], batch_s: Sequence[float], max_batch: int, target: int
) -> float:
    """When `waiting[target]` would be answered if batches form as `take_batch` forms them.

    `worker_free`: when the batch running now ends (or now, when none runs).
    """
    t = worker_free
    remaining = list(range(len(waiting)))
    while remaining:
        ready = [i for i in remaining if waiting[i].ready_at <= t]
        if not ready:
            t = min(waiting[i].ready_at for i in remaining)
            continue
        chosen = [ready[k] for k in take_batch(t, [waiting[i] for i in ready], batch_s, max_batch)]
        t += batch_s[len(chosen)]
        if target in chosen:
            return t
        remaining = [i for i in remaining if i not in chosen]
    return math.inf  # target not among `waiting`


def ready_times(now: float, started: Sequence[float | None], threads: int, prepare_s: float) -> list[float]:
    """When each request still being prepared will be ready, in arrival order (a FIFO pool).

    `started[i]`: when its preparation began, or None while it waits for a thread.
    """
    running = [max(now, s + prepare_s) for s in started if s is not None]
    free = sorted(running) + [now] * max(0, threads - len(running))
    heapq.heapify(free)
    out = []
    for s in started:
        if s is not None:
            out.append(max(now, s + prepare_s))
        else:
            begin = heapq.heappop(free) if free else now
            out.append(begin + prepare_s)
            heapq.heappush(free, begin + prepare_s)
    return out


def retry_after_ms(seconds: float) -> int:
    """A retry hint: `seconds` until a retry could be admitted, as whole milliseconds in [1, 60000]."""
    return int(min(_MAX_RETRY_MS, max(1, math.ceil(seconds * 1e3))))
