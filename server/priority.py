"""Compute threads yield to I/O threads: refusals and health answers must not queue behind inference.

On Linux the nice value and the scheduling policy are properties of each thread, and a thread
starts with its creator's, so lowering the threads that load the model and run batches lowers
the ONNX Runtime and torch worker pools they create. Lowering needs no privilege (raising back
would).

Two strategies (`--compute-priority`):
- `nice`: the compute threads run N nice levels below the rest. The scheduler still lets a
  running compute thread finish part of its slice before a waking I/O thread gets the core.
- `idle`: the compute threads are SCHED_IDLE: they run only when no other thread of their
  cgroup wants a core, and any such thread that wakes preempts them at once. A busy process
  in the same cgroup (say a robot's control loop started from the same shell) then starves the
  model, so this is for a server with its cgroup to itself (a container, a systemd service).
"""

from __future__ import annotations

import functools
import logging
import os
import sys
import threading

log = logging.getLogger(__name__)

NICE, IDLE = "nice", "idle"
COMPUTE_PRIORITIES = (NICE, IDLE)


def check_compute_priority(policy: str) -> None:
    """ValueError unless `policy` is one of COMPUTE_PRIORITIES (the config and the call share it)."""
    if policy not in COMPUTE_PRIORITIES:
        raise ValueError(
            f"unknown compute priority {policy!r}: compute_priority must be one of {', '.join(COMPUTE_PRIORITIES)}"
        )


def lower_this_thread(policy: str, niceness: int) -> None:
    """Run the calling thread below the process's main thread, by `policy` (COMPUTE_PRIORITIES);
    `niceness` (0..19) is the `nice` strategy's step. Nothing elsewhere than Linux. Idempotent: a
    thread that inherited the lower priority keeps it, not twice lowered."""
    check_compute_priority(policy)
    if not sys.platform.startswith("linux"):
        return
    thread = threading.get_native_id()
    if policy == IDLE:
        if _is_idle(thread):
            return
        try:
            os.sched_setscheduler(thread, os.SCHED_IDLE, os.sched_param(0))
            return
        except PermissionError:  # a seccomp profile may forbid the call: nice still works
            _warn_idle_refused()
    _lower_nice(thread, niceness)


def describe_this_thread() -> str:
    """How the calling thread is scheduled, for the start-up log: "SCHED_IDLE" or "nice N"."""
    if not sys.platform.startswith("linux"):
        return "the platform's default priority"
    thread = threading.get_native_id()
    return "SCHED_IDLE" if _is_idle(thread) else f"nice {os.getpriority(os.PRIO_PROCESS, thread)}"


def _is_idle(thread: int) -> bool:
    return os.sched_getscheduler(thread) == os.SCHED_IDLE


def _lower_nice(thread: int, niceness: int) -> None:
    if niceness <= 0:
        return
    main = os.getpriority(os.PRIO_PROCESS, os.getpid())  # the main thread's id is the process id
    target = min(19, main + niceness)
    if os.getpriority(os.PRIO_PROCESS, thread) < target:
        os.setpriority(os.PRIO_PROCESS, thread, target)


@functools.cache
def _warn_idle_refused() -> None:
    log.warning("SCHED_IDLE is not allowed here (seccomp?): compute threads use --compute-nice instead")
