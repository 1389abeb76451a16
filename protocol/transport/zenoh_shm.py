"""Frame-sized query payloads written once into zenoh shared memory instead of handed over as bytes.

zenoh copies a `bytes` payload into a buffer of its own, and, to a peer on the same host, copies
that again into shared memory (its transport optimisation, on by default). A payload written
into a shared-memory buffer here is sent as it is: a request's pieces go from the frame into the
buffer (`payload`), so zenoh copies nothing (0.2-0.5 ms less per 4.4 MB frame on this
machine, docs/benchmarks.md). To a peer on another host zenoh sends the buffer's bytes as it
would any payload.

One pool serves every transport of the process (a fleet has one transport per replica), made
at the first large payload. Anything that goes wrong here (no shared memory in this zenoh
build or on this host, the pool full of frames still in flight) falls back to the plain bytes
payload: shared memory is a shortcut, never a reason for a request to fail.
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, Any

from ..request_body import RequestBody, as_bytes

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

MIN_PAYLOAD_BYTES = 1 << 20  # below this the copies cost less than the allocation
POOL_BYTES = 32 << 20  # frames in flight at once: 7 raw 1280x720 frames
IN_FLIGHT = 4  # a payload larger than POOL_BYTES / IN_FLIGHT goes as bytes


class SharedMemoryPool:
    """Allocates payload buffers from one zenoh shared-memory provider; thread-safe."""

    def __init__(self, pool_bytes: int = POOL_BYTES) -> None:
        self.pool_bytes = pool_bytes
        self.written = 0  # payloads sent from shared memory
        self.fell_back = 0  # large payloads sent as bytes: the pool was full
        self._lock = threading.Lock()
        self._provider: Any = None
        self._policy: Any = None  # try, else collect released buffers, else defragment
        self._unavailable = False

    def payload(self, message: bytes | RequestBody) -> bytes | zenoh.ZBytes:
        """The message as a shared-memory payload, or as bytes (`message` itself, or its parts
        joined) where that is not worth it or not possible. A body's parts go in as 256 KiB pieces,
        each copied from the frame and then into the buffer while still in cache (0.12-0.25 ms less
        per 4.4 MB frame here than joining the message first)."""
        import zenoh

        body = message if isinstance(message, RequestBody) else RequestBody((message,))
        buffer = self._buffer(body.size)
        if buffer is None:
            return as_bytes(message)
        offset = 0
        for piece in body.chunks():  # a bytes message is one piece
            buffer[offset : offset + len(piece)] = piece
            offset += len(piece)
        return zenoh.ZBytes(buffer)

    def _buffer(self, size: int) -> Any:
        """A shared-memory buffer of `size` bytes; None: send bytes instead."""
        if size < MIN_PAYLOAD_BYTES or size > self.pool_bytes // IN_FLIGHT or self._unavailable:
            return None
        import zenoh

        with self._lock:
            try:
                provider = self._provider or self._open()
                if provider is None:
                    return None
                buffer = provider.alloc(size, self._policy)
            except zenoh.ZError:  # every buffer is still held by a frame in flight
                self.fell_back += 1
                return None
            self.written += 1
        return buffer

    def _open(self) -> Any:
        """The provider, made once; None (and never tried again) where shared memory is unavailable."""
        import zenoh

        try:
            import zenoh.shm as shm

            self._provider = shm.ShmProvider.default_backend(self.pool_bytes)
        except (ImportError, AttributeError, zenoh.ZError) as exc:
            self._unavailable = True
            log.info("zenoh shared memory unavailable (%s); frames go as plain payloads", exc)
            return None
        self._policy = shm.GarbageCollect(shm.JustAlloc(), shm.Defragment())
        return self._provider


_pool: SharedMemoryPool | None = None
_pool_lock = threading.Lock()


def process_pool() -> SharedMemoryPool:
    """The process's pool (its shared memory is only mapped at the first large payload)."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = SharedMemoryPool()
        return _pool
