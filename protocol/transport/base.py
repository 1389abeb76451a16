"""What every byte transport offers, and the one error it raises when the server cannot be reached."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from ..request_body import RequestBody


class TransportError(ConnectionError):
    """The server could not be reached or did not answer in time.

    A server's structured error (`wire.ErrorReply`) is not a TransportError: it is a normal reply.
    """


@dataclass(frozen=True)
class RequestHints:
    """Fields of an infer payload repeated beside it, for a server to read before the payload.

    HTTP sends them as headers, so that an overloaded server refuses a 4 MB body before
    buffering, parsing or decoding it (docs/protocol.md, "Admission"); each must equal the
    payload's own field.
    """

    request_id: str
    robot_id: str
    deadline_ms: float | None = None


class Transport(Protocol):
    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes: ...

    def metadata(self, timeout: float) -> bytes: ...

    def close(self) -> None: ...


@runtime_checkable
class StreamingTransport(Protocol):
    """A transport that can send a request's parts while the rest is still being copied (optional).

    `PolicyClient` uses `infer_body` where a transport has it and `infer(body.join())` elsewhere,
    so a transport written for bytes needs nothing new.
    """

    def infer_body(self, body: RequestBody, timeout: float, hints: RequestHints | None = None) -> bytes: ...
