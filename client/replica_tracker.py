"""Which rise-serve replicas are live under a key prefix, from their liveliness tokens.

A ready replica holds the token `<prefix>/alive/<zid>` (server/zenoh_server.py). The token
goes away when the replica starts draining (SIGTERM) or when its session ends: a crashed
process's TCP link closes at once, and a silent network partition ends at the session's
lease expiry (10 s by default). A liveliness subscriber sees both as a DELETE.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from ..protocol.keys import alive_pattern, replica_of_alive_key
from .rendezvous import rank

log = logging.getLogger(__name__)

MAX_QUARANTINE_DOUBLINGS = 4  # a replica failing in a row is quarantined at most 2**4 = 16 x quarantine_s


class ReplicaTracker:
    """The live replica ids under one prefix, kept current by a liveliness subscriber.

    Thread-safe; one tracker can serve every robot of a process (pass it to each
    FleetZenohTransport). A replica that failed a request is `suspect` for `quarantine_s`:
    rankings put it last until then, or until its token is declared again.
    """

    def __init__(
        self, session: zenoh.Session, prefix: str, quarantine_s: float = 5.0, discovery_timeout_s: float = 2.0
    ):
        """Follow `<prefix>/alive/*` on `session`; returns once the replicas that exist now are
        known, or after `discovery_timeout_s`. Raises zenoh.ZError if the session cannot query."""
        if quarantine_s < 0 or discovery_timeout_s <= 0:
            raise ValueError("quarantine_s must be >= 0 and discovery_timeout_s > 0")
        self.session, self.prefix = session, prefix.rstrip("/")
        self.quarantine_s = quarantine_s
        self._changed = threading.Condition()
        self._live: set[str] = set()
        self._heard: set[str] | None = set()  # replicas the subscriber reported, until the start is done
        self._suspect_until: dict[str, float] = {}
        self._strikes: dict[str, int] = {}  # failures in a row, per replica (an answer clears them)
        # The live set comes from the subscriber alone: its history (the tokens that exist when
        # it is declared) and then every change arrive in order, so it never keeps a replica
        # that has gone. The subscriber does not say when its history is complete; the get
        # below, made first, says which replicas to wait for. (On a session that has just
        # opened, a liveliness get made after declaring a liveliness subscriber answers empty
        # in zenoh 1.10, hence this order.)
        expected = self._listed(discovery_timeout_s)
        self._subscriber = session.liveliness().declare_subscriber(
            alive_pattern(self.prefix), self._on_sample, history=True
        )
        with self._changed:
            # a replica that went away between the get and the subscriber is never reported: the
            # wait then ends at the timeout, which only a start during a change can cost
            self._changed.wait_for(lambda: expected <= (self._heard or set()), discovery_timeout_s)
            self._heard = None

    # ------------------------------------------------------------ events
    def _replica_of(self, key_expr: object) -> str | None:
        return replica_of_alive_key(self.prefix, str(key_expr))

    def _listed(self, timeout: float) -> set[str]:
        """The replicas whose tokens the network lists now (one liveliness get)."""
        found = set()
        for reply in self.session.liveliness().get(alive_pattern(self.prefix), timeout=timeout):
            if reply.ok is not None and (replica := self._replica_of(reply.ok.key_expr)) is not None:
                found.add(replica)
        return found

    def _on_sample(self, sample: zenoh.Sample) -> None:
        replica = self._replica_of(sample.key_expr)
        if replica is None:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self._changed:
            if self._heard is not None:
                self._heard.add(replica)
            self._suspect_until.pop(replica, None)
            self._strikes.pop(replica, None)
            if up:
                self._live.add(replica)
            else:
                self._live.discard(replica)
            self._changed.notify_all()
        log.info("replica %s %s under %s", replica, "up" if up else "gone", self.prefix)

    # ------------------------------------------------------------ queries
    def live(self) -> frozenset[str]:
        with self._changed:
            return frozenset(self._live)

    def ranking(self, key: str) -> list[str]:
        """Live replicas for `key`, most preferred first; suspects after the others."""
        now = time.monotonic()
        with self._changed:
            live = set(self._live)
            suspects = {r for r in live if self._suspect_until.get(r, 0.0) > now}
        # a suspect is still better than nothing: it comes last rather than not at all
        return rank(key, live - suspects) + rank(key, suspects)

    def suspect(self, replica: str) -> None:
        """Put `replica` last in every ranking (it failed a request): for quarantine_s, doubled for each
        failure in a row (at most MAX_QUARANTINE_DOUBLINGS times), so a replica that keeps its token but
        never answers is tried ever more rarely instead of every quarantine_s."""
        with self._changed:
            if replica in self._live:
                strikes = self._strikes[replica] = self._strikes.get(replica, 0) + 1
                doublings = min(strikes - 1, MAX_QUARANTINE_DOUBLINGS)
                self._suspect_until[replica] = time.monotonic() + self.quarantine_s * 2**doublings

    def answered(self, replica: str) -> None:
        """`replica` served a request: its failures in a row start again from none."""
        with self._changed:
            self._strikes.pop(replica, None)
            self._suspect_until.pop(replica, None)

    def wait_for(self, condition: Callable[[frozenset[str]], bool], timeout: float) -> bool:
        """Block until `condition(live set)` holds; False if it still does not after `timeout`."""
        with self._changed:
            return self._changed.wait_for(lambda: condition(frozenset(self._live)), timeout)

    def close(self) -> None:
        self._subscriber.undeclare()
