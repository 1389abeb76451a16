"""Keep memory that inference frees for the next request instead of handing it back to the kernel.

glibc's malloc serves a large allocation with a fresh `mmap` (above its mmap threshold: 128 KiB,
raised as such blocks are freed, never above 32 MiB) and unmaps it on `free`, and it returns
the top of the heap to the kernel once more than 128 KiB there are free. Every request then
faults in its big buffers page by page again, each page zeroed by the kernel first. The sparse
encoder allocates buffers of 5-70 MB per batch (neighbour tables, gathered rows, products), so
a batch of 8 gained almost nothing over batch 1 there (1.05-1.08x; 1.62-1.73x with this,
docs/benchmarks.md, "The allocator A/B"). Raising both thresholds keeps those pages mapped: the
process's resident size stays at its peak instead of breathing with every request.

Process-wide and irreversible (glibc offers no way back to its dynamic threshold), so only
process entry points call it: the server's pipeline factory, rise-infer, the benchmarks.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
RETAIN_BYTES = 1 << 30  # blocks up to this size come from the heap, and this much free heap stays mapped

_applied: int | None = None


def retain_freed_memory(limit: int = RETAIN_BYTES) -> bool:
    """Serve blocks below `limit` bytes from the heap and keep up to `limit` free bytes mapped.

    Returns True where it took effect (glibc), False where the C library has no `mallopt`
    (musl, macOS): there it changes nothing, and nothing else depends on it.
    """
    global _applied
    if _applied == limit:
        return True
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is None:
        log.debug("no mallopt in this C library: freed memory goes back to the system as usual")
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    if not (mallopt(_M_MMAP_THRESHOLD, limit) and mallopt(_M_TRIM_THRESHOLD, limit)):
        log.warning("mallopt refused a %d-byte threshold: freed memory goes back to the system as usual", limit)
        return False
    _applied = limit
    return True
