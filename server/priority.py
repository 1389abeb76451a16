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
    """Run the calling thread `niceness` (0..19) below the process's main thread; nothing elsewhere
    than Linux. Idempotent: a thread that inherited the lower priority keeps it, not twice lowered."""
    if niceness <= 0 or not sys.platform.startswith("linux"):
        return
    main = os.getpriority(os.PRIO_PROCESS, os.getpid())  # the main thread's id is the process id
    thread = threading.get_native_id()
    target = min(19, main + niceness)
    if os.getpriority(os.PRIO_PROCESS, thread) < target:
        os.setpriority(os.PRIO_PROCESS, thread, target)
