"""Compute threads run at a lower priority than the server's I/O threads, and pass it on:
by nice value or as SCHED_IDLE (`--compute-priority`)."""

from __future__ import annotations

import os
import sys
import threading
import time

import pytest
from engine_fakes import FakePipeline, envelope, make_engine

from rise_serve.export.runtime_options import RuntimeOptions
from rise_serve.server import priority
from rise_serve.server.config import EngineConfig
from rise_serve.server.priority import IDLE, NICE, describe_this_thread, lower_this_thread

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")


def _nice(thread_id: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, thread_id)


def _policy(thread_id: int) -> int:
    return os.sched_getscheduler(thread_id)


def _here() -> tuple[int, int]:
    """(scheduling policy, nice value) of the calling thread."""
    me = threading.get_native_id()
    return _policy(me), _nice(me)


def test_lowering_one_thread_leaves_the_others_and_is_inherited_by_the_threads_it_starts():
    seen: dict[str, int] = {}

    def child() -> None:
        seen["child"] = _nice(threading.get_native_id())

    def compute() -> None:
        seen["before"] = _nice(threading.get_native_id())
        lower_this_thread(NICE, 5)
        seen["after"] = _nice(threading.get_native_id())
        started = threading.Thread(target=child)  # as a runtime's worker pool is started
        started.start()
        started.join()
        lower_this_thread(NICE, 5)  # again, as a worker started from a lowered thread does
        seen["again"] = _nice(threading.get_native_id())

    thread = threading.Thread(target=compute)
    thread.start()
    thread.join()
    assert seen["after"] == min(19, seen["before"] + 5)
    assert seen["again"] == seen["after"], "lowered once, not once per call"
    assert seen["child"] == seen["after"], "a thread starts with its creator's priority"
    assert _nice(threading.get_native_id()) == seen["before"], "the calling thread only"


def test_idle_makes_one_thread_sched_idle_and_the_threads_it_starts_but_no_other():
    seen: dict[str, int | str] = {}
    before = _policy(threading.get_native_id())

    def child() -> None:
        seen["child"] = _policy(threading.get_native_id())

    def compute() -> None:
        lower_this_thread(IDLE, 5)
        seen["after"] = _policy(threading.get_native_id())
        seen["described"] = describe_this_thread()
        started = threading.Thread(target=child)
        started.start()
        started.join()
        lower_this_thread(IDLE, 5)  # a worker started from a lowered thread: already idle, no error
        seen["again"] = _policy(threading.get_native_id())

    thread = threading.Thread(target=compute)
    thread.start()
    thread.join()
    assert before == os.SCHED_OTHER
    assert seen == {"after": os.SCHED_IDLE, "child": os.SCHED_IDLE, "again": os.SCHED_IDLE, "described": "SCHED_IDLE"}
    assert describe_this_thread() == f"nice {_nice(threading.get_native_id())}", "what the start-up log says"
    assert _policy(threading.get_native_id()) == os.SCHED_OTHER, "the calling thread only"


def test_where_sched_idle_is_refused_the_thread_is_niced_instead_and_a_warning_says_so(monkeypatch, caplog):
    def refused(*_args: object) -> None:
        raise PermissionError(1, "Operation not permitted")  # as under a seccomp profile that answers EPERM

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    priority._warn_idle_refused.cache_clear()  # warned once per process: this test must see it
    seen: dict[str, tuple[int, int]] = {}

    def compute() -> None:
        seen["before"] = _here()
        lower_this_thread(IDLE, 4)
        seen["after"] = _here()

    with caplog.at_level("WARNING", logger="rise_serve.server.priority"):
        thread = threading.Thread(target=compute)
        thread.start()
        thread.join()
    assert seen["after"] == (os.SCHED_OTHER, min(19, seen["before"][1] + 4))
    assert "SCHED_IDLE is not allowed" in caplog.text


class _RecordingPipeline(FakePipeline):
    """Records the priority of the threads that prepare frames and run batches."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: dict[str, tuple[int, int]] = {}

    def prepare(self, frame):
        self.seen["prepare"] = _here()
        return super().prepare(frame)

    def run(self, clouds, noise, exclusive=False):
        self.seen["run"] = _here()
        return super().run(clouds, noise, exclusive)


@pytest.mark.parametrize("priority", [IDLE, NICE])
def test_the_engine_prepares_and_runs_at_the_chosen_priority_and_leaves_its_caller_alone(priority):
    pipeline = _RecordingPipeline()
    caller = _here()
    engine = make_engine(pipeline, compute_priority=priority, compute_nice=7)
    try:
        assert engine.submit(envelope(1), time.monotonic()).result(10).timings.batch_size == 1
    finally:
        engine.shutdown(5)
    lowered = (os.SCHED_IDLE, caller[1]) if priority == IDLE else (os.SCHED_OTHER, min(19, caller[1] + 7))
    assert pipeline.seen == {"prepare": lowered, "run": lowered}
    assert _here() == caller, "submitting (the I/O side) is not lowered"


def test_priority_and_encoder_threads_are_checked_where_they_are_set():
    with pytest.raises(ValueError, match="compute_nice"):
        EngineConfig(compute_nice=20)
    with pytest.raises(ValueError, match="compute_priority"):
        EngineConfig(compute_priority="realtime")
    with pytest.raises(ValueError, match="unknown compute priority"):
        lower_this_thread("realtime", 5)
    with pytest.raises(ValueError, match="encoder_threads"):
        RuntimeOptions(encoder_threads=-1)
    assert RuntimeOptions(threads=3, encoder_threads=0).resolved_encoder_threads() == 3
    assert RuntimeOptions(threads=3).resolved_encoder_threads() == 1
