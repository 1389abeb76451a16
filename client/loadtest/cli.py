"""rise-load: load-test a rise-serve server with recorded frames from simulated robots."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ...protocol.arguments import add_options, build_config
from ...protocol.status_line import StatusLine
from ...protocol.transport import TransportError
from .config import LoadConfig, Objectives
from .connect import ConnectError, Target, connect
from .payloads import load_templates
from .plot import PlotUnavailable, plot_runs, require_matplotlib
from .progress import header_line, run_line
from .report import RunResult, build_report, check_slo
from .samples import Sample, stopped_answering
from .sweep import SETTLE_TIMEOUT_S, run_one
from .table import results_table, stages_table

# A robot thread waiting for the GIL gets it within this, not Python's default 5 ms, so that the load
# generator's own waits do not inflate the latencies it measures (refusal p99 at 4 C_sat ~3.5 ms lower,
# docs/benchmarks.md "Compute threads as SCHED_IDLE").
GIL_SWITCH_S = 0.001

DESCRIPTION = """\
Load-test a rise-serve server: N simulated robots each send recorded RGB-D frames at a fixed
rate, and what an overloaded server is judged by is reported separately: goodput (ok replies
per second), refusals ('overloaded': how many, how fast, the retry hints) and the latency of
answered requests; plus other errors, the server's stage times and its compute capacity.

The load is open loop: every robot sends on its own fixed schedule (a random phase, then one
request per period) whether or not earlier replies have arrived, and latency is measured from
the intended send time. A slow server therefore cannot slow the load down and hide its own
latency, and a late send counts its lateness. Each frame's request is encoded once and
reused, so the generator itself stays cheap.

Latency percentiles are over ok replies; errors (the server's codes such as 'overloaded',
plus 'timeout' and 'transport') are counted per code. A deadline miss is an accepted request
that gave the robot no chunk in time: an ok reply later than --deadline-ms (default: one
period, i.e. after the next frame was due), a 'deadline_exceeded' error, or a timeout.

Before each robot count one probe request is sent and waited for: the server answers it only
after any backlog (requests an earlier run gave up on), so every count starts on an idle
server. The probe's deadline_ms is the whole wait allowed, so a server's admission control
takes it even when its default budget (--max-wait-ms) is shorter than one inference. Probes
are not counted in the results (the report lists them as settle_requests).
"""

EPILOG = """\
exit status: 0 done (and every --slo-* met), 1 an SLO was violated, 2 usage or connection error
(also when the server stops answering mid-run: the last second of requests or more all failed to
connect), 130 interrupted; an ended sweep still reports the robot counts that finished.

examples:
  rise-load --frames recordings/run1 --transport zenoh --robots 4 --hz 10 --duration 30
  rise-load --frames recordings/run1 --transport http --server http://gpu-box:8000 --token $TOKEN \\
      --robots 1 2 4 8 --hz 5 --duration 20 --report load.json --plot load.png
  rise-load --frames recordings/run1 --transport zenoh --robots 8 --hz 10 --slo-p99-ms 250   # deployment gate
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-load", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    groups = add_options(p, LoadConfig)
    out = p.add_argument_group("output")
    out.add_argument("--report", type=Path, metavar="FILE.json", help="write the full report as JSON")
    out.add_argument("--plot", type=Path, metavar="FILE.png", help="plot latency over time and its distribution")
    out.add_argument("--quiet", action="store_true", help="no progress display")
    add_options(p, Objectives, groups)
    return p


def config_from_args(args: argparse.Namespace) -> LoadConfig:
    return build_config(LoadConfig, args)


def _fail(message: str) -> int:
    print(f"rise-load: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
        objectives = build_config(Objectives, args)
    except ValueError as exc:
        parser.error(str(exc))  # exits with status 2 and the usage line
    sys.setswitchinterval(GIL_SWITCH_S)
    for path in (args.report, args.plot):
        if path is not None and not path.parent.is_dir():
            return _fail(f"{path.parent} does not exist: create it, so the results of the run can be written")
    try:
        if args.plot:
            require_matplotlib()
    except PlotUnavailable as exc:
        return _fail(str(exc))
    status = StatusLine(enabled=not args.quiet)
    status.show(f"loading frames from {config.frames} ...", force=True)
    try:
        deadline = config.late_after_ms if config.send_deadline else None
        templates = load_templates(
            config.frames, config.color_encoding, config.depth_encoding, config.max_frames, deadline
        )
        # The idle probe's deadline is the whole wait allowed: a server that admits by predicted
        # latency takes it (behind any backlog) where its default budget would refuse it.
        probe = load_templates(config.frames, max_frames=1, deadline_ms=SETTLE_TIMEOUT_S * 1e3)[0]
    except (OSError, ValueError) as exc:
        return _fail(f"cannot use {config.frames} as recorded frames: {exc}")
    status.show(f"connecting to {config.server} ({config.transport}) ...", force=True)
    try:
        target = connect(config)
    except ConnectError as exc:
        return _fail(str(exc))
    print(header_line(config, target, len(templates)), file=sys.stderr)
    runs: list[tuple[RunResult, list[Sample]]] = []
    stopped: int | None = None  # the exit status when a sweep ends early
    try:
        for robots in config.robots:
            runs.append(run_one(config, robots, templates, probe, target, status))
            status.done(run_line(runs[-1][0]))
            if (since := stopped_answering(runs[-1][1])) is not None:
                stopped = _fail(
                    f"the server stopped answering {since:.1f} s into the run of {robots} robot(s): every request "
                    "since failed to connect; the report holds what was measured"
                )
                break
    except KeyboardInterrupt:
        stopped = 130
    except TransportError as exc:
        stopped = _fail(f"{exc}; the report holds the robot counts that finished")
    finally:
        target.close()
    if not runs:
        return stopped or 130
    return _finish(args, config, objectives, target, runs, stopped)


def _finish(
    args: argparse.Namespace,
    config: LoadConfig,
    objectives: Objectives,
    target: Target,
    runs: list[tuple[RunResult, list[Sample]]],
    stopped: int | None,
) -> int:
    results = [result for result, _ in runs]
    slo = check_slo(results, objectives.slo_p99_ms, objectives.slo_error_rate)
    report = build_report(config, target.describe(), results, slo)
    print(results_table(results))
    print("\nserver stages, mean ms over ok replies (queue_wait includes decode):")
    print(stages_table(results))
    if args.report:
        try:
            args.report.write_text(report.to_json())
        except OSError as exc:  # after the whole sweep: the tables above stay on the screen
            return _fail(f"cannot write the report {args.report}: {exc.strerror or exc}")
        print(f"\nreport: {args.report}")
    if args.plot:
        title = f"rise-load: {config.transport} -> {target.metadata.model_name}, {config.hz:g} Hz per robot"
        plot_runs(runs, args.plot, title)
        print(f"plot: {args.plot}")
    for violation in slo.violations:
        print(f"SLO violated: {violation}", file=sys.stderr)
    if stopped is not None:
        return stopped
    return 0 if slo.passed else 1


if __name__ == "__main__":
    sys.exit(main())
