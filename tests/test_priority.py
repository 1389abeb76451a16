"""Compute threads run at a lower priority than the server's I/O threads, and pass it on."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from rise_serve.export.runtime_options import RuntimeOptions
from rise_serve.server.config import EngineConfig
from rise_serve.server.priority import lower_this_thread

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")


def _nice(thread_id: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, thread_id)


def test_lowering_one_thread_leaves_the_others_and_is_inherited_by_the_threads_it_starts():
    seen: dict[str, int] = {}

    def child() -> None:
        seen["child"] = _nice(threading.get_native_id())

    def compute() -> None:
        seen["before"] = _nice(threading.get_native_id())
        lower_this_thread(5)
        seen["after"] = _nice(threading.get_native_id())
        started = threading.Thread(target=child)  # as a runtime's worker pool is started
        started.start()
        started.join()
        lower_this_thread(5)  # again, as a worker started from a lowered thread does
        seen["again"] = _nice(threading.get_native_id())

    thread = threading.Thread(target=compute)
    thread.start()
    thread.join()
    assert seen["after"] == min(19, seen["before"] + 5)
    assert seen["again"] == seen["after"], "lowered once, not once per call"
    assert seen["child"] == seen["after"], "a thread starts with its creator's priority"
    assert _nice(threading.get_native_id()) == seen["before"], "the calling thread only"


def test_priority_and_encoder_threads_are_checked_where_they_are_set():
    with pytest.raises(ValueError, match="compute_nice"):
        EngineConfig(compute_nice=20)
    with pytest.raises(ValueError, match="encoder_threads"):
        RuntimeOptions(encoder_threads=-1)
    assert RuntimeOptions(threads=3, encoder_threads=0).resolved_encoder_threads() == 3
    assert RuntimeOptions(threads=3).resolved_encoder_threads() == 1
