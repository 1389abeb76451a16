"""Zenoh byte transport: queries on <prefix>/infer and <prefix>/metadata."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from ..defaults import LOCAL_ZENOH_ENDPOINT
from ..keys import infer_key, metadata_key
from ..request_body import RequestBody, as_bytes
from .base import RequestHints, TransportError
from .discovery import discover, wrong_prefix_hint
from .zenoh_shm import SharedMemoryPool, process_pool

if TYPE_CHECKING:
    import zenoh

DISCOVERY_TIMEOUT_S = 1.0  # servers on the network answer metadata at once


class ZenohTransport:
    """Thread-safe (a zenoh session is). The token rides as the query attachment.

    Pass `session` to share one session between several transports (e.g. one per replica of a
    fleet); the transport then leaves closing it to the caller. Frame-sized payloads go from
    zenoh shared memory unless `shared_memory` is False (docs/protocol.md).
    """

    def __init__(
        self,
        prefix: str,
        connect: tuple[str, ...] = (LOCAL_ZENOH_ENDPOINT,),
        token: str | None = None,
        mode: str = "client",
        session: zenoh.Session | None = None,
        shared_memory: bool = True,
        config_file: str | None = None,
        explain_silence: bool = True,
    ):
        """explain_silence: when nothing answers, look for the prefixes that do (a wrong prefix is the
        usual cause) and say so in the error."""
        import zenoh

        from ..zenoh_config import zenoh_config, zenoh_error_text

        self.prefix = prefix.rstrip("/")
        self._owns_session = session is None
        try:
            # a config file (TLS, user/password) starts the session's settings; `connect` still wins
            self._session = session or zenoh.open(zenoh_config(mode, connect=connect, config_file=config_file))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open a zenoh session to {list(connect)}: {zenoh_error_text(exc)}") from exc
        self._token = token.encode() if token else None
        self._no_answer_hint: str | None = None  # found once per run of unanswered queries
        self._explain_silence = explain_silence
        # frames written once into shared memory (protocol/transport/zenoh_shm.py); False: as bytes
        self._shared_memory: SharedMemoryPool | None = process_pool() if shared_memory else None

    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes:
        # hints stay unused: a Zenoh server gets the whole query at once and parses it in place
        return self._infer(payload, timeout)

    def infer_body(self, body: RequestBody, timeout: float, hints: RequestHints | None = None) -> bytes:
        """A request's parts, written straight into the shared-memory payload (no joined copy first)."""
        return self._infer(body, timeout)

    def _infer(self, message: bytes | RequestBody, timeout: float) -> bytes:
        sent = as_bytes(message) if self._shared_memory is None else self._shared_memory.payload(message)
        return self._query(infer_key(self.prefix), sent, timeout)

    def metadata(self, timeout: float) -> bytes:
        return self._query(metadata_key(self.prefix), b"", timeout)

    def _query(self, key: str, payload: bytes | zenoh.ZBytes, timeout: float) -> bytes:
        import zenoh

        from ..zenoh_config import zenoh_error_text

        started = time.monotonic()
        try:
            replies = self._session.get(key, payload=payload, attachment=self._token, timeout=timeout)
            for reply in replies:
                sample = reply.ok if reply.ok is not None else reply.err
                body = sample.payload.to_bytes()
                if reply.ok is None and not _looks_like_msgpack_map(body):
                    # zenoh's own error replies (e.g. "Timeout") are text, not protocol messages
                    raise TransportError(f"zenoh query {key} failed: {body.decode(errors='replace')}")
                self._no_answer_hint = None
                return body
        except zenoh.ZError as exc:
            raise TransportError(f"zenoh query {key} failed: {zenoh_error_text(exc)}") from exc
        waited = time.monotonic() - started
        # a query that ends early had no queryable to wait for (none matched, or its replica went away)
        when = f"within {timeout:.1f} s" if waited >= 0.9 * timeout else f"(the query ended after {waited:.2f} s)"
        explained = f"; {self._who_answers()}" if self._explain_silence else ""
        raise TransportError(f"no rise-serve replica answered on {key} {when}{explained}")

    def _who_answers(self) -> str:
        """Which prefixes do answer: asked once until a query is answered again (a wrong prefix is common)."""
        import zenoh

        if self._no_answer_hint is None:
            try:
                found = discover(self._session, self._token, DISCOVERY_TIMEOUT_S)
            except zenoh.ZError:
                return "no other rise-serve could be looked for"
            self._no_answer_hint = wrong_prefix_hint(found, self.prefix)
        return self._no_answer_hint

    def close(self) -> None:
        if self._owns_session:
            self._session.close()


def _looks_like_msgpack_map(body: bytes) -> bool:
    return bool(body) and (0x80 <= body[0] <= 0x8F or body[0] in (0xDE, 0xDF))
