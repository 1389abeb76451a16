"""One measured request, as the runner records it and the report and plot read it."""

from __future__ import annotations

from dataclasses import dataclass

from ...protocol.wire import ServerTimings

OK = "ok"
# Outcomes besides OK and the server's ErrorCode values (overloaded, deadline_exceeded, ...):
TIMEOUT = "timeout"  # no answer within --timeout
TRANSPORT = "transport"  # connection refused or lost, zenoh routing failure
BAD_REPLY = "bad_reply"  # an answer that is not a valid protocol reply


STOPPED_AFTER_S = 1.0  # a run whose last this-many seconds of sends all failed to connect: the server stopped


def stopped_answering(samples: list[Sample], span_s: float = STOPPED_AFTER_S) -> float | None:
    """When the server stopped answering: the send time that begins the unbroken run of transport
    failures (refused or lost connections, no route) ending the run, if it lasts span_s or more;
    None if the server answered (anything, a refusal too) until near the end."""
    ordered = sorted(samples, key=lambda s: s.sent)
    since = None
    for sample in reversed(ordered):
        if sample.outcome != TRANSPORT:
            break
        since = sample.sent
    return since if since is not None and ordered[-1].sent - since >= span_s else None


@dataclass(frozen=True)
class Sample:
    """Times are seconds after the run's start on this machine's monotonic clock."""

    robot: int
    seq: int
    intended: float  # when the schedule wanted it sent
    sent: float  # when it actually left (later than intended if the generator lagged)
    done: float  # when the reply (or the failure) arrived
    outcome: str  # OK, an ErrorCode value, TIMEOUT, TRANSPORT or BAD_REPLY
    timings: ServerTimings | None = None  # the server's stage times, for OK replies
    server_ms: float | None = None  # receipt to reply on the server's clock, for OK replies
    warmup: bool = False  # due during the warm-up: excluded from the results
    retry_after_ms: int | None = None  # the server's retry hint, for refusals

    @property
    def latency_ms(self) -> float:
        """From the intended send to the reply: what the robot waited, lateness of the send included."""
        return (self.done - self.intended) * 1e3

    @property
    def service_ms(self) -> float:
        """From the actual send to the reply: the server and the network only."""
        return (self.done - self.sent) * 1e3

    @property
    def send_lag_ms(self) -> float:
        return (self.sent - self.intended) * 1e3
