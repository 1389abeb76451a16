"""Injected network latency: a transport wrapper that delays each direction of every call."""

from __future__ import annotations

import time

from ...protocol.transport import RequestHints, Transport


class DelayedTransport:
    """Adds `one_way_s` before the request leaves and again before the reply is handed back."""

    def __init__(self, inner: Transport, one_way_s: float):
        if one_way_s < 0:
            raise ValueError(f"latency must be non-negative, got {one_way_s}")
        self.inner, self.one_way_s = inner, one_way_s

    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes:
        time.sleep(self.one_way_s)
        reply = self.inner.infer(payload, timeout, hints)
        time.sleep(self.one_way_s)
        return reply

    def metadata(self, timeout: float) -> bytes:
        time.sleep(self.one_way_s)
        reply = self.inner.metadata(timeout)
        time.sleep(self.one_way_s)
        return reply

    def close(self) -> None:
        self.inner.close()
