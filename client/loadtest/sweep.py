"""One robot count of a sweep: wait for an idle server, run the schedule, summarise."""

from __future__ import annotations

import time
from collections.abc import Sequence

from ...protocol.status_line import StatusLine
from .config import LoadConfig
from .connect import Target
from .payloads import PayloadTemplate
from .progress import describe
from .report import RunResult, robots_label, summarise
from .runner import LoadRun, RunPlan, robot_name, settle
from .samples import Sample

SETTLE_TIMEOUT_S = 300.0  # a full server queue on a slow CPU takes minutes to work off


def run_one(
    config: LoadConfig,
    robots: int,
    templates: Sequence[PayloadTemplate],
    probe: PayloadTemplate,
    target: Target,
    status: StatusLine,
) -> tuple[RunResult, list[Sample]]:
    plan = RunPlan(robots, config.hz, config.duration, config.warmup, config.timeout, config.seed)
    transports = [target.make_transport(robot_name(robot)) for robot in range(robots)]
    settled = 0
    run = LoadRun(plan, templates, transports)
    try:
        status.show(f"[{robots_label(robots)}] waiting until the server is idle ...", force=True)
        settled = settle(transports[0], probe, SETTLE_TIMEOUT_S)
        run.start()
        while run.running():
            status.show(describe(plan, run.snapshot()))
            time.sleep(0.05)
    except KeyboardInterrupt:
        run.stop()
        status.done(f"interrupted: waiting for the {run.snapshot().in_flight} requests in flight ...")
        run.wait()
        raise
    finally:
        for transport in transports:
            transport.close()
    samples = run.wait()
    return summarise(plan, config.late_after_ms, samples, settled, config.capacity), samples
