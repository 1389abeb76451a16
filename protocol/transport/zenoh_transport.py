"""Zenoh byte transport: queries on <prefix>/infer and <prefix>/metadata."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..defaults import LOCAL_ZENOH_ENDPOINT
from ..keys import infer_key, metadata_key
from .base import TransportError

if TYPE_CHECKING:
    import zenoh


class ZenohTransport:
    """Thread-safe (a zenoh session is). The token rides as the query attachment.

    Pass `session` to share one session between several transports (e.g. one per replica of a
    fleet); the transport then leaves closing it to the caller.
    """

    def __init__(
        self,
        prefix: str,
        connect: tuple[str, ...] = (LOCAL_ZENOH_ENDPOINT,),
        token: str | None = None,
        mode: str = "client",
        session: zenoh.Session | None = None,
    ):
        import zenoh

        from ..zenoh_config import zenoh_config

        self.prefix = prefix.rstrip("/")
        self._owns_session = session is None
        try:
            self._session = session or zenoh.open(zenoh_config(mode, connect=connect))
        except zenoh.ZError as exc:
            raise TransportError(f"cannot open a zenoh session to {list(connect)}: {exc}") from exc
        self._token = token.encode() if token else None

    def infer(self, payload: bytes, timeout: float) -> bytes:
        return self._query(infer_key(self.prefix), payload, timeout)

    def metadata(self, timeout: float) -> bytes:
        return self._query(metadata_key(self.prefix), b"", timeout)

    def _query(self, key: str, payload: bytes, timeout: float) -> bytes:
        import zenoh

        try:
            replies = self._session.get(key, payload=payload, attachment=self._token, timeout=timeout)
            for reply in replies:
                sample = reply.ok if reply.ok is not None else reply.err
                body = sample.payload.to_bytes()
                if reply.ok is None and not _looks_like_msgpack_map(body):
                    # zenoh's own error replies (e.g. "Timeout") are text, not protocol messages
                    raise TransportError(f"zenoh query {key} failed: {body.decode(errors='replace')}")
                return body
        except zenoh.ZError as exc:
            raise TransportError(f"zenoh query {key} failed: {exc}") from exc
        raise TransportError(f"no rise-serve replica answered on {key} within {timeout:.1f} s")

    def close(self) -> None:
        if self._owns_session:
            self._session.close()


def _looks_like_msgpack_map(body: bytes) -> bool:
    return bool(body) and (0x80 <= body[0] <= 0x8F or body[0] in (0xDE, 0xDF))
