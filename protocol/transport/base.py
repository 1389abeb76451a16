"""What every byte transport offers, and the one error it raises when the server cannot be reached."""

from __future__ import annotations

from typing import Protocol


class TransportError(ConnectionError):
    """The server could not be reached or did not answer in time.

    A server's structured error (`wire.ErrorReply`) is not a TransportError: it is a normal reply.
    """


class Transport(Protocol):
    def infer(self, payload: bytes, timeout: float) -> bytes: ...

    def metadata(self, timeout: float) -> bytes: ...

    def close(self) -> None: ...
