"""Zenoh transport: queryables on <prefix>/infer and <prefix>/metadata, a liveliness token while ready.

Each replica also answers on its own keys, <prefix>/replica/<zid>/{infer,metadata}, and
announces itself with the liveliness token <prefix>/alive/<zid>; a fleet client uses these
to spread robots over replicas and to notice when one goes away (docs/deploy.md).

Every query is answered (a reply or an error reply) and then explicitly finalised, so a
client's get() never waits for its timeout. The token travels as the query's attachment.
"""

from __future__ import annotations

import logging
from concurrent.futures import Future

import zenoh

from ..protocol.keys import alive_key, infer_key, metadata_key, replica_prefix
from ..protocol.zenoh_config import zenoh_error_text
from .service import InferenceService, Outcome

log = logging.getLogger(__name__)


def _payload(query: zenoh.Query) -> bytes:
    return query.payload.to_bytes() if query.payload is not None else b""


def _token(query: zenoh.Query) -> bytes | None:
    return query.attachment.to_bytes() if query.attachment is not None else None


class ZenohServer:
    def __init__(self, service: InferenceService, session: zenoh.Session, prefix: str):
        self.service, self.session, self.prefix = service, session, prefix.rstrip("/")
        self.replica_id = str(session.zid())
        self.infer_key = infer_key(self.prefix)
        self.metadata_key = metadata_key(self.prefix)
        self.alive_key = alive_key(self.prefix, self.replica_id)
        replica = replica_prefix(self.prefix, self.replica_id)
        self._queryables = [
            # complete=True: a query on the shared key goes to one replica, not to every one of them
            session.declare_queryable(self.infer_key, lambda q: self._on_infer(q, self.infer_key), complete=True),
            session.declare_queryable(
                self.metadata_key, lambda q: self._on_metadata(q, self.metadata_key), complete=True
            ),
            session.declare_queryable(infer_key(replica), lambda q: self._on_infer(q, infer_key(replica))),
            session.declare_queryable(metadata_key(replica), lambda q: self._on_metadata(q, metadata_key(replica))),
        ]
        self._alive: zenoh.LivelinessToken | None = None

    def set_ready(self, ready: bool) -> None:
        """Announce (or withdraw) this replica through a liveliness token."""
        if ready and self._alive is None:
            self._alive = self.session.liveliness().declare_token(self.alive_key)
        elif not ready and self._alive is not None:
            self._alive.undeclare()
            self._alive = None

    def close(self) -> None:
        self.set_ready(False)
        for queryable in self._queryables:
            queryable.undeclare()
        self._queryables = []

    def _on_metadata(self, query: zenoh.Query, key: str) -> None:
        try:
            self._answer(query, key, self.service.metadata_body(_token(query)))
        finally:
            query.drop()

    def _on_infer(self, query: zenoh.Query, key: str) -> None:
        # Runs on a zenoh thread: hand the work to the engine and reply when it is done.
        try:
            pending = self.service.infer(_payload(query), _token(query), "zenoh")
        except BaseException:
            query.drop()
            raise
        pending.add_done_callback(lambda done: self._complete(query, key, done))

    def _complete(self, query: zenoh.Query, key: str, done: Future) -> None:
        try:
            self._answer(query, key, done.result())
        except zenoh.ZError as exc:  # the querier may have gone away; nothing else to do
            log.warning("could not deliver a reply on %s: %s", key, zenoh_error_text(exc))
        finally:
            query.drop()

    @staticmethod
    def _answer(query: zenoh.Query, key: str, outcome: Outcome) -> None:
        if outcome.error is None:
            query.reply(key, outcome.body)
        else:
            query.reply_err(outcome.body)
