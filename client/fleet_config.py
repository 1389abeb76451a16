"""How hard a fleet transport tries before it gives up on a replica (ClientConfig.fleet)."""

from __future__ import annotations

from dataclasses import dataclass

from ..protocol.options import option


@dataclass(frozen=True)
class FleetConfig:
    attempt_timeout_s: float = option(
        # A dead replica's queries end at once (its router finalises them); this bound is for one
        # that is connected but does not answer.
        "one replica's turn, s: above the slowest good answer under load, below the robot's own timeout "
        "(ClientConfig.request_timeout_s, 3 s by default) so a second replica still gets a turn",
        1.5,
    )
    quarantine_s: float = option(
        "how long a replica that failed stays at the end of every ranking, s; doubled for each failure in a "
        "row (up to 16x), so a replica that holds its token but never answers costs a turn ever more rarely",
        5.0,
    )
    discovery_timeout_s: float = option("how long the transport waits for the router's list of live replicas, s", 2.0)
    spill_on_overload: bool = option(
        "a draining or full replica answers 'overloaded': try the robot's next replica then", True
    )

    def __post_init__(self) -> None:
        if not self.attempt_timeout_s > 0:
            raise ValueError("attempt_timeout_s must be positive")
        if self.quarantine_s < 0:
            raise ValueError("quarantine_s must be >= 0")
        if not self.discovery_timeout_s > 0:
            raise ValueError("discovery_timeout_s must be positive")
