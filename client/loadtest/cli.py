"""rise-load: load-test a rise-serve server with recorded frames from simulated robots."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ...protocol.images import COLOR_ENCODINGS, DEPTH_ENCODINGS
from ..transport import TransportError
from .config import DEFAULT_SERVER, TRANSPORTS, LoadConfig
from .connect import ConnectError, Target, connect
from .payloads import load_templates
from .plot import PlotUnavailable, plot_runs, require_matplotlib
from .progress import StatusLine, header_line, run_line
from .report import RunResult, build_report, check_slo
from .samples import Sample
from .sweep import run_one
from .table import results_table, stages_table

DESCRIPTION = """\
Load-test a rise-serve server: N simulated robots each send recorded RGB-D frames at a fixed
rate, and the round-trip latency, achieved rate, errors and the server's stage times are
reported.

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
server. Probes are not counted in the results (the report lists them as settle_requests).
"""

EPILOG = """\
exit status: 0 done (and every --slo-* met), 1 an SLO was violated, 2 usage or connection error
(also when the server stops answering mid-sweep), 130 interrupted; an ended sweep still reports
the robot counts that finished.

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
    p.add_argument(
        "--frames", type=Path, required=True, metavar="DIR", help="recorded-frame folder (rise-record makes one)"
    )
    p.add_argument("--transport", choices=TRANSPORTS, required=True, help="how robots reach the server")
    p.add_argument(
        "--server",
        metavar="ADDRESS",
        help=f"http: a URL (default {DEFAULT_SERVER['http']}); zenoh: an endpoint (default {DEFAULT_SERVER['zenoh']})",
    )
    p.add_argument(
        "--key-prefix",
        metavar="PREFIX",
        help="Zenoh key prefix of the model (default: discovered by querying rise/*/metadata, "
        "which finds a server started with the default prefix rise/<model-name>)",
    )
    p.add_argument(
        "--token",
        metavar="T",
        default=os.environ.get("RISE_SERVE_TOKEN"),
        help="access token (default: $RISE_SERVE_TOKEN)",
    )
    load = p.add_argument_group("load")
    load.add_argument(
        "--robots", type=int, nargs="+", default=[1], metavar="N", help="robot count; several run in turn (a sweep)"
    )
    load.add_argument(
        "--hz", type=float, default=10.0, metavar="F", help="requests per second per robot (default %(default)s)"
    )
    load.add_argument(
        "--duration",
        type=float,
        default=10.0,
        metavar="S",
        help="measured seconds per robot count (default %(default)s)",
    )
    load.add_argument(
        "--warmup",
        type=float,
        default=1.0,
        metavar="S",
        help="seconds of load before measuring, not counted (default %(default)s)",
    )
    load.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds before a request counts as 'timeout' (default %(default)s)",
    )
    load.add_argument(
        "--deadline-ms",
        type=float,
        metavar="MS",
        help="an ok reply later than this after its intended send is a deadline miss (default: one period)",
    )
    load.add_argument(
        "--send-deadline",
        action="store_true",
        help="put the deadline in the requests too, so the server answers 'deadline_exceeded' instead of "
        "computing work it starts too late",
    )
    load.add_argument("--color-encoding", choices=COLOR_ENCODINGS, default="raw", help="(default %(default)s)")
    load.add_argument("--depth-encoding", choices=DEPTH_ENCODINGS, default="raw", help="(default %(default)s)")
    load.add_argument("--max-frames", type=int, metavar="N", help="use only the first N recorded frames (less memory)")
    load.add_argument(
        "--seed", type=int, default=0, metavar="N", help="seed of the robots' schedule phases (default 0)"
    )
    out = p.add_argument_group("output")
    out.add_argument("--report", type=Path, metavar="FILE.json", help="write the full report as JSON")
    out.add_argument("--plot", type=Path, metavar="FILE.png", help="plot latency over time and its distribution")
    out.add_argument("--quiet", action="store_true", help="no progress display")
    slo = p.add_argument_group("service-level objectives (exit status 1 when violated, for deployment gates)")
    slo.add_argument(
        "--slo-p99-ms", type=float, metavar="MS", help="every robot count's p99 latency must be at most this"
    )
    slo.add_argument(
        "--slo-error-rate",
        type=float,
        metavar="FRACTION",
        help="every robot count's error fraction must be at most this",
    )
    return p


def config_from_args(args: argparse.Namespace) -> LoadConfig:
    if args.slo_p99_ms is not None and args.slo_p99_ms <= 0:
        raise ValueError("--slo-p99-ms must be positive")
    if args.slo_error_rate is not None and not 0 <= args.slo_error_rate <= 1:
        raise ValueError("--slo-error-rate is a fraction in [0, 1]")
    return LoadConfig(
        frames=args.frames,
        transport=args.transport,
        server=args.server or DEFAULT_SERVER[args.transport],
        robots=tuple(args.robots),
        hz=args.hz,
        duration=args.duration,
        warmup=args.warmup,
        token=args.token,
        timeout=args.timeout,
        key_prefix=args.key_prefix,
        color_encoding=args.color_encoding,
        depth_encoding=args.depth_encoding,
        deadline_ms=args.deadline_ms,
        send_deadline=args.send_deadline,
        max_frames=args.max_frames,
        seed=args.seed,
    )


def _fail(message: str) -> int:
    print(f"rise-load: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))  # exits with status 2 and the usage line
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
        # The idle probe carries no deadline: the server must not drop it before the backlog is done.
        probe = templates[0] if deadline is None else load_templates(config.frames, max_frames=1)[0]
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
    except KeyboardInterrupt:
        stopped = 130
    except TransportError as exc:
        stopped = _fail(f"{exc}; the report holds the robot counts that finished")
    finally:
        target.close()
    if not runs:
        return stopped or 130
    return _finish(args, config, target, runs, stopped)


def _finish(
    args: argparse.Namespace,
    config: LoadConfig,
    target: Target,
    runs: list[tuple[RunResult, list[Sample]]],
    stopped: int | None,
) -> int:
    results = [result for result, _ in runs]
    slo = check_slo(results, args.slo_p99_ms, args.slo_error_rate)
    report = build_report(config, target.describe(), results, slo)
    print(results_table(results))
    print("\nserver stages, mean ms over ok replies (queue_wait includes decode):")
    print(stages_table(results))
    if args.report:
        args.report.write_text(report.to_json())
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
