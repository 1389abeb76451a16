"""Byte transports to a rise-serve server: send an encoded message, get the encoded answer.

`HttpTransport` (POST /v1/infer, GET /v1/metadata) and `ZenohTransport` (queries on
`<prefix>/infer` and `<prefix>/metadata`) move bytes only; `wire` encodes and decodes them.
They live in the kernel so that any tool can talk to a server without the robot client:
`rise_serve.client` builds its named transports (and fleets) on them. httpx and zenoh load
when a transport of theirs is made, not when this package is imported.
"""

from .base import RequestHints, StreamingTransport, Transport, TransportError
from .http_transport import HttpTransport
from .zenoh_transport import ZenohTransport

__all__ = ["HttpTransport", "RequestHints", "StreamingTransport", "Transport", "TransportError", "ZenohTransport"]
