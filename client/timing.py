"""When to ask for the next chunk, and how long a chunk stays usable (docs/client.md, "Timing").

A chunk made from a frame captured at c covers c .. c + (T - 1 + offset) * dt. A request sent
now arrives one round trip R later, so it must go out while the actions already covered last
longer than R: the client asks when the covered time ahead drops below the lead
p99(R) + margin + one control tick, with p99 over the recent round trips. When R is longer
than about half a chunk, that is before the previous reply is back: requests then overlap,
spaced at least median(R) / max_in_flight apart so that they stay evenly spread (bunched
requests arrive together and leave a hole after them), and never closer than 1.25x the time
the server spends on a request (queue wait included): faster than that they only queue there,
so a saturated server, or one shared by a fleet, sees one request at a time from each robot.
"""

from __future__ import annotations

from collections import deque

MIN_SAMPLES = 5  # round trips measured before the prior is no longer consulted
SERVER_HEADROOM = 1.25  # overlapping requests keep the server at most ~80 % busy with this robot
PRIOR_CHUNK_STEPS = 20  # the official RISE horizon, assumed until the first chunk shows the real one


def chunk_age_limit(num_actions: int, dt: float, offset_steps: int, explicit: float | None) -> float:
    """Seconds after its frame during which a chunk may be used: its own length unless set explicitly."""
    return explicit if explicit is not None else (num_actions + offset_steps) * dt


def usable_span(num_actions: int, dt: float, offset_steps: int, explicit_age_s: float | None) -> float:
    """Seconds from a chunk's frame to the last instant it proposes a target for."""
    last_action = (num_actions - 1 + offset_steps) * dt
    return min(last_action, chunk_age_limit(num_actions, dt, offset_steps, explicit_age_s))


class RoundTrips:
    """The most recent round trips (send to usable reply, on the client clock) and their p99.

    Percentiles are computed when a sample is added (the request thread), not when they are read
    (every control tick).
    """

    def __init__(self, window: int = 50, prior_s: float = 1.0):
        self.prior_s = prior_s
        self._samples: deque[float] = deque(maxlen=window)
        self._p99 = self._median = prior_s

    def add(self, seconds: float) -> None:
        self._samples.append(seconds)
        self._p99, self._median = self._percentile(0.99), self._percentile(0.5)

    def __len__(self) -> int:
        return len(self._samples)

    def p99(self) -> float:
        """Nearest-rank 99th percentile; until MIN_SAMPLES are in, at least the prior."""
        return self._p99

    def median(self) -> float:
        return self._median

    def _percentile(self, q: float) -> float:
        ordered = sorted(self._samples)
        value = ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]
        return value if len(ordered) >= MIN_SAMPLES else max(value, self.prior_s)


class RequestPlanner:
    """Decides at each tick whether a request should go out, from how long the actions in hand last."""

    def __init__(
        self,
        tick_s: float,
        margin_s: float,
        fixed_lead_s: float | None = None,
        window: int = 50,
        prior_s: float = 1.0,
        max_in_flight: int = 1,
    ):
        self.tick_s, self.margin_s, self.fixed_lead_s = tick_s, margin_s, fixed_lead_s
        self.max_in_flight = max_in_flight
        self.round_trips = RoundTrips(window, prior_s)
        self.server_time = RoundTrips(window, prior_s=0.0)  # seconds each request spent in the server

    def observe(self, round_trip_s: float, server_s: float) -> None:
        self.round_trips.add(round_trip_s)
        self.server_time.add(server_s)

    def lead(self) -> float:
        """Ask when less than this many seconds of actions remain covered."""
        if self.fixed_lead_s is not None:
            return self.fixed_lead_s
        return self.round_trips.p99() + self.margin_s + self.tick_s

    def spacing(self) -> float:
        """The shortest time between two requests while targets are still covered."""
        return max(self.round_trips.median() / self.max_in_flight, SERVER_HEADROOM * self.server_time.median())

    def due(self, now: float, covered_until: float, last_sent: float) -> bool:
        """Whether to send now, given the targets covered by chunks in hand and on their way."""
        if covered_until <= now:
            return True  # nothing to execute: ask at once
        return covered_until - now < self.lead() and now - last_sent >= self.spacing()
