"""A Zenoh transport for fleets: one robot, several rise-serve replicas behind routers.

Each replica answers on its own keys `<prefix>/replica/<zid>/{infer,metadata}` and holds
the liveliness token `<prefix>/alive/<zid>` while ready (server/zenoh_server.py). This
transport follows those tokens (replica_tracker.py), sends each robot to the replica that
rendezvous hashing ranks first for its id (rendezvous.py), and when that replica fails
(no answer, a link error, or 'overloaded' while it drains) tries the next one in the same
robot's ranking, all within the caller's timeout. With no replica known yet it falls back
to the shared `<prefix>/infer` key. Design and failure bounds: docs/deploy.md.

    transport = FleetZenohTransport("rise/my-policy", "arm-3", connect=("tcp/router:7447",))
    client = PolicyClient(transport, "arm-3")     # use the same robot id in both

A RiseClient gets one with `ClientConfig(transport="fleet", ...)` (client/transports.py).

Inference requests are idempotent (the model is stateless; the seed or noise travels with
the request), so sending one again to another replica is safe.
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from ..protocol.defaults import LOCAL_ZENOH_ENDPOINT
from ..protocol.keys import replica_prefix
from ..protocol.request_body import RequestBody
from ..protocol.transport import RequestHints, TransportError, ZenohTransport
from ..protocol.wire import ErrorCode, ErrorReply, ProtocolError, decode_reply
from ..protocol.zenoh_config import zenoh_config, zenoh_error_text
from .fleet_config import FleetConfig
from .replica_tracker import ReplicaTracker

log = logging.getLogger(__name__)


class FleetZenohTransport:
    """The Transport protocol (infer, metadata, close) over every live replica of a prefix.

    Thread-safe. Several robots in one process can share a session and a tracker:
    `FleetZenohTransport(prefix, robot, session=s, tracker=t)`; the transport closes only
    what it opened itself.
    """

    def __init__(
        self,
        prefix: str,
        robot_id: str,
        connect: tuple[str, ...] = (LOCAL_ZENOH_ENDPOINT,),
        token: str | None = None,
        mode: str = "client",
        session: zenoh.Session | None = None,
        tracker: ReplicaTracker | None = None,
        config: FleetConfig | None = None,
        config_file: str | None = None,
    ):
        if not robot_id:
            raise ValueError("robot_id is the routing key and must not be empty")
        self.prefix, self.robot_id = prefix.rstrip("/"), robot_id
        if tracker is not None and tracker.prefix != self.prefix:
            raise ValueError(f"tracker follows {tracker.prefix!r}, not {self.prefix!r}")
        self.config = config or FleetConfig()
        self._token = token
        if session is None and tracker is not None:
            session = tracker.session
        self._owns_session, self._owns_tracker = session is None, tracker is None
        try:
            if session is None:  # a config file (TLS, user/password) starts its settings; `connect` still wins
                session = zenoh.open(zenoh_config(mode, connect=connect, config_file=config_file))
            self._session = session
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open a zenoh session to {list(connect)}: {zenoh_error_text(exc)}") from exc
        try:
            self.tracker = tracker or ReplicaTracker(
                self._session, self.prefix, self.config.quarantine_s, self.config.discovery_timeout_s
            )
        except zenoh.ZError as exc:
            if self._owns_session:
                self._session.close()
            raise TransportError(f"cannot follow the replicas under {self.prefix}: {zenoh_error_text(exc)}") from exc
        self._lock = threading.Lock()
        self._routes: dict[str, ZenohTransport] = {}
        self._last_replica: str | None = None
        self._failovers = 0

    # ------------------------------------------------------------ Transport protocol
    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes:
        return self._call("infer", RequestBody((payload,)), timeout)  # over Zenoh the hints are not needed

    def infer_body(self, body: RequestBody, timeout: float, hints: RequestHints | None = None) -> bytes:
        return self._call("infer", body, timeout)  # each attempt writes the parts into its own payload

    def metadata(self, timeout: float) -> bytes:
        return self._call("metadata", None, timeout)

    def close(self) -> None:
        if self._owns_tracker:
            self.tracker.close()
        if self._owns_session:
            self._session.close()

    # ------------------------------------------------------------ what happened
    @property
    def last_replica(self) -> str | None:
        """The replica id that gave the last answer; None before one, or after a shared-key answer."""
        with self._lock:
            return self._last_replica

    @property
    def failovers(self) -> int:
        """How many times a call moved on from a replica that failed or was full."""
        with self._lock:
            return self._failovers

    def ranking(self) -> list[str]:
        """This robot's replicas in the order they would be tried now."""
        return self.tracker.ranking(self.robot_id)

    # ------------------------------------------------------------ routing
    def _route(self, replica: str | None) -> ZenohTransport:
        """A ZenohTransport on one replica's keys (or the shared keys), over the shared session."""
        prefix = self.prefix if replica is None else replica_prefix(self.prefix, replica)
        with self._lock:
            route = self._routes.get(prefix)
            if route is None:
                # no prefix hint on silence: in a fleet it would be wrong advice, and the lookup can
                # wait on the very replica that hangs
                route = self._routes[prefix] = ZenohTransport(
                    prefix, token=self._token, session=self._session, explain_silence=replica is None
                )
            return route

    def _call(self, endpoint: str, payload: RequestBody | None, timeout: float) -> bytes:
        deadline = time.monotonic() + timeout
        tried: list[str] = []
        failures: list[str] = []
        full_reply: bytes | None = None
        while (remaining := deadline - time.monotonic()) > 0:
            candidates = [r for r in self.tracker.ranking(self.robot_id) if r not in tried]
            if not candidates and not tried:
                # no replica has announced itself (yet): any replica on the shared key
                body = self._send(self._route(None), payload, remaining)
                self._answered(None)
                return body
            if not candidates:
                break
            replica = candidates[0]
            tried.append(replica)
            try:
                body = self._send(self._route(replica), payload, min(remaining, self.config.attempt_timeout_s))
            except TransportError as exc:
                self.tracker.suspect(replica)
                failures.append(f"{replica}: {exc}")
                self._moved_on(replica, str(exc))
                continue
            if endpoint == "infer" and self.config.spill_on_overload and _is_overloaded(body):
                full_reply = body
                self._moved_on(replica, "overloaded")
                continue
            self.tracker.answered(replica)
            self._answered(replica)
            return body
        if full_reply is not None:  # every replica was full: the caller sees the structured error
            return full_reply
        detail = "; ".join(failures) or "no time left"
        raise TransportError(f"robot {self.robot_id}: no replica under {self.prefix} answered ({detail})")

    @staticmethod
    def _send(route: ZenohTransport, payload: RequestBody | None, timeout: float) -> bytes:
        """An inference request (a bytes message is a one-part body), or None: the metadata."""
        return route.metadata(timeout) if payload is None else route.infer_body(payload, timeout)

    def _answered(self, replica: str | None) -> None:
        with self._lock:
            self._last_replica = replica

    def _moved_on(self, replica: str, reason: str) -> None:
        with self._lock:
            self._failovers += 1
        log.warning("robot %s: replica %s did not serve (%s); moving on", self.robot_id, replica, reason)


def _is_overloaded(body: bytes) -> bool:
    # Replies are about 1 KB (actions and timings), so decoding one here costs microseconds.
    try:
        reply = decode_reply(body)
    except ProtocolError:
        return False
    return isinstance(reply, ErrorReply) and reply.code is ErrorCode.OVERLOADED
