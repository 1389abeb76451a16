"""Zenoh transport: queryables on <prefix>/infer and <prefix>/metadata, a liveliness token while ready.

Each replica also answers on its own keys, <prefix>/replica/<zid>/{infer,metadata}, and
announces itself with the liveliness token <prefix>/alive/<zid>; a fleet client uses these
to spread robots over replicas and to notice when one goes away (docs/deploy.md).

Every query is answered (a reply or an error reply) and then explicitly finalised, so a
client's get() never waits for its timeout. The token travels as the query's attachment.

A query whose key expression has wildcards reaches several of this session's queryables at
once (`<prefix>/**` matches the shared and the replica keys). Each query is answered once: a
replica key leaves any query that also matches the shared key to the shared queryable, and
an infer query must name its key exactly (a wildcard one is refused `bad_request`, never
computed: a frame is meant for one server, not for every server the wildcard reaches).
"""

from __future__ import annotations

import logging
from concurrent.futures import Future

import zenoh

from ..protocol.keys import alive_key, infer_key, metadata_key, replica_prefix
from ..protocol.wire import ErrorCode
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
        own_infer, own_metadata = infer_key(replica), metadata_key(replica)
        shared_infer, shared_metadata = zenoh.KeyExpr(self.infer_key), zenoh.KeyExpr(self.metadata_key)
        self._queryables = [
            # complete=True: a query on the shared key goes to one replica, not to every one of them
            session.declare_queryable(self.infer_key, lambda q: self._on_infer(q, self.infer_key), complete=True),
            session.declare_queryable(
                self.metadata_key, lambda q: self._on_metadata(q, self.metadata_key), complete=True
            ),
            session.declare_queryable(own_infer, lambda q: self._unless(q, shared_infer, self._on_infer, own_infer)),
            session.declare_queryable(
                own_metadata, lambda q: self._unless(q, shared_metadata, self._on_metadata, own_metadata)
            ),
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

    @staticmethod
    def _unless(query: zenoh.Query, shared: zenoh.KeyExpr, handle, key: str) -> None:
        """Handle a query on a replica key, unless the shared key's queryable gets it too."""
        if query.key_expr.intersects(shared):
            query.drop()  # finalised without a reply here: the shared queryable answers it
        else:
            handle(query, key)

    def _on_metadata(self, query: zenoh.Query, key: str) -> None:
        try:
            self._answer(query, key, self.service.metadata_body(_token(query)))
        finally:
            query.drop()

    def _on_infer(self, query: zenoh.Query, key: str) -> None:
        # Runs on a zenoh thread: hand the work to the engine and reply when it is done.
        if _has_wildcards(query.key_expr):
            self._refuse_wildcard(query, key)
            return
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

    def _refuse_wildcard(self, query: zenoh.Query, key: str) -> None:
        try:
            message = f"query {key} by its exact key; {query.key_expr} is a wildcard and could reach several servers"
            self._answer(query, key, self.service.error(ErrorCode.BAD_REQUEST, message, None, "zenoh"))
        finally:
            query.drop()

    @staticmethod
    def _answer(query: zenoh.Query, key: str, outcome: Outcome) -> None:
        if outcome.error is None:
            query.reply(key, outcome.body)
        else:
            query.reply_err(outcome.body)


def _has_wildcards(key_expr: zenoh.KeyExpr) -> bool:
    return "*" in str(key_expr)
