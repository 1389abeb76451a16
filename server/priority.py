"""Compute threads yield to I/O threads: refusals and health answers must not queue behind inference.

On Linux the nice value is a property of each thread, and a thread starts with its creator's, so
lowering the threads that load the model and run batches lowers the ONNX Runtime and torch worker
pools they create. Raising a nice value needs no privilege (lowering it back would).
"""

from __future__ import annotations

import os
import sys
import threading


def lower_this_thread(niceness: int) -> None:
    """Add `niceness` (0..19) to the calling thread's nice value; nothing elsewhere than Linux."""
    if niceness <= 0 or not sys.platform.startswith("linux"):
        return
    thread = threading.get_native_id()
    os.setpriority(os.PRIO_PROCESS, thread, min(19, os.getpriority(os.PRIO_PROCESS, thread) + niceness))
