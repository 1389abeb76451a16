"""The connection the request threads share, replaced without cutting requests still using it."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from ..protocol.transport import TransportError
from .policy_client import PolicyClient


class SharedConnection:
    """One PolicyClient for every request thread.

    After a transport failure, `retire()` makes the next request open a fresh one (it
    re-resolves and re-connects; the old one may be wedged). The retired one is closed when
    the last request still using it returns: closing it at once would fail those requests too.
    """

    def __init__(self, connect: Callable[[], PolicyClient]):
        self._connect = connect
        self._lock = threading.Lock()
        self._current: PolicyClient | None = None
        self._users: dict[int, int] = {}  # id(client) -> requests using it
        self._closed: set[int] = set()
        self._shut = False  # close() was called: no new connection is opened

    @contextmanager
    def use(self) -> Iterator[PolicyClient]:
        with self._lock:
            if self._shut:
                raise TransportError("the client is closed")
            if self._current is None:
                self._current = self._connect()
            client = self._current
            self._users[id(client)] = self._users.get(id(client), 0) + 1
        try:
            yield client
        finally:
            with self._lock:
                self._users[id(client)] -= 1
                last = self._users[id(client)] == 0
                if last:
                    del self._users[id(client)]
                close = last and client is not self._current and id(client) not in self._closed
                if close:
                    self._closed.add(id(client))
            if close:
                client.close()

    def retire(self, client: PolicyClient) -> None:
        with self._lock:
            if self._current is client:
                self._current = None

    def close(self) -> None:
        """Close the current connection now (requests still out on it fail: the client is shutting down)."""
        with self._lock:
            self._shut = True
            client, self._current = self._current, None
            if client is not None:
                self._closed.add(id(client))
        if client is not None:
            client.close()
