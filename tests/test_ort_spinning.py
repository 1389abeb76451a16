"""--spin always lets ONNX Runtime's workers busy-wait only while a model runs.

A pool left spinning after its run takes a core from the stage after it (preprocessing, the
encoder, the other session) on a machine with few cores, so the sessions stop their workers
when a run returns. Measured here on the workers themselves: the CPU time they use while the
pipeline sits idle after a run.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rise_serve.export.runtime import OnnxPipeline
from rise_serve.export.runtime_options import RuntimeOptions

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads per-thread CPU time from /proc")

TASKS = Path("/proc/self/task")
TICK_S = 1 / os.sysconf("SC_CLK_TCK")


def _threads() -> set[int]:
    return {int(name) for name in os.listdir(TASKS)}


def _cpu_ticks(tid: int) -> int:
    """utime + stime of one thread of this process, in clock ticks (0 once it has exited)."""
    try:
        stat = (TASKS / str(tid) / "stat").read_text()
    except FileNotFoundError:
        return 0
    fields = stat.rsplit(")", 1)[1].split()  # the name in parentheses may hold spaces
    return int(fields[11]) + int(fields[12])  # fields 14 and 15 of proc_pid_stat(5)


def test_spinning_workers_stop_when_a_run_returns(golden_bundle):
    before = _threads()
    pipeline = OnnxPipeline(golden_bundle, RuntimeOptions(threads=2, encoder_threads=1, spin="always"))
    workers = _threads() - before
    assert workers, "a 2-thread session starts a worker thread"
    session = pipeline.transformer
    width = session.get_inputs()[0].shape[-1]
    feed = {
        "tokens": np.zeros((1, 33, width), dtype=np.float32),
        "pos": np.zeros((1, 33, width), dtype=np.float32),
        "padding_mask": np.zeros((1, 33), dtype=bool),
    }
    busy = sum(_cpu_ticks(t) for t in workers)
    for _ in range(20):  # long enough that the workers take part and spin between operators
        session.run(None, feed)
    assert sum(_cpu_ticks(t) for t in workers) > busy, "the workers never ran"
    idle_from = sum(_cpu_ticks(t) for t in workers)
    time.sleep(0.4)
    # ONNX Runtime's own default keeps spinning for ~40 ms after each run (4 ticks on the EPYC)
    spent = (sum(_cpu_ticks(t) for t in workers) - idle_from) * TICK_S
    assert spent <= 0.01, f"the workers used {spent * 1e3:.0f} ms of CPU while no run was in progress"
