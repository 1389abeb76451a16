"""Overload: capacity C, then 2x and 4x C offered by 8 robots; goodput, answered latency, refusals,
and health endpoints while saturated. One server, one run, numbers against their own baselines.

    python bench/overload.py [--transports zenoh http] [--seconds 20] [--out out/overload]
                             [--serve-args "--compute-priority idle"]   # as deploy/ runs rise-serve

Per transport:
1. batch-1 service time S1: lone requests one after the other (median round trip).
2. capacity, 8 robots in a closed loop (each sends its next frame when answered; a refusal is
   retried after its hint): C_sat with no budget that could refuse them (the server batches as
   it likes, answers come ~1 s late), and C with every request's deadline_ms = BUDGET x S1, the
   most the server answers within the latency goal below. Offered loads are multiples of C_sat.
3. 2C and 4C offered open loop by 8 robots (rise-load, the same deadline_ms), with /healthz,
   /readyz and /metrics probed every 100 ms during 4C; and 4C once more without deadline_ms
   (the server's --max-wait-ms default, 1 s, is the budget then).
Goals (issue 11): goodput >= 0.9 C; p99 of answered requests <= 2 S1; refusals p99 < 20 ms;
health p99 < 50 ms. rise-load's reports and plots (capacity drawn as a line) go to --out.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import httpx

from common import REPO, Server, cpu_line, default_frames, golden_checkpoint, percentile, run_rise_load
from rise_serve.client.policy_client import PolicyClient
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import HttpTransport, ZenohTransport
from rise_serve.protocol.wire import ErrorCode, InferReply

PREFIX = "rise/golden"
ROBOTS = 8
BUDGET = 1.8  # deadline_ms = BUDGET x S1: under 2 S1, leaving room for the transport
LEVELS = ("2C-deadline", "4C-deadline", "4C-max-wait")
MAX_WAIT_MS = 1000.0  # rise-serve's default --max-wait-ms: the budget of a request without deadline_ms
SATURATION_DEADLINE_MS = 600_000  # a budget no saturated server misses: capacity is measured unrefused


def client(server: Server, transport: str, robot: str) -> PolicyClient:
    made = HttpTransport(server.url) if transport == "http" else ZenohTransport(PREFIX, (server.zenoh_endpoint,))
    return PolicyClient(made, robot, timeout=60)


def batch1_ms(server: Server, transport: str, frames: list, count: int = 8) -> float:
    """Median round trip of lone requests (each admitted: a budget no server misses)."""
    robot = client(server, transport, "s1")
    times = []
    try:
        for i in range(count + 2):
            result = robot.infer(frames[i % len(frames)], seed=i, deadline_ms=600_000)
            if not isinstance(result.reply, InferReply):
                raise SystemExit(f"a lone request failed: {result.reply}")
            times.append(result.round_trip_ms)
    finally:
        robot.close()
    return statistics.median(times[2:])


def capacity(server: Server, transport: str, frames: list, deadline_ms: float, seconds: float) -> float:
    """ok replies per second with 8 robots that each wait for their answer (closed loop)."""
    start, stop = time.monotonic() + 2.0, time.monotonic() + 2.0 + seconds  # 2 s to fill the pipeline
    counted = [0] * ROBOTS

    def robot(i: int) -> None:
        me = client(server, transport, f"c{i}")
        k = 0
        try:
            while time.monotonic() < stop:
                result = me.infer(frames[(i + k) % len(frames)], seed=k, deadline_ms=deadline_ms)
                k += 1
                if isinstance(result.reply, InferReply):
                    counted[i] += start <= time.monotonic() <= stop
                elif result.reply.code is ErrorCode.OVERLOADED:
                    time.sleep((result.reply.retry_after_ms or 10) / 1e3)
        finally:
            me.close()

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(ROBOTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(counted) / seconds


def late_answers(server: Server) -> float:
    """The server's count of answers given after the time admission promised (rise_late_answers_total)."""
    text = httpx.get(f"{server.url}/metrics", timeout=10).text
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith("rise_late_answers_total"))


class HealthProbe(threading.Thread):
    """GET /healthz, /readyz and /metrics in turn every 100 ms; latencies per endpoint."""

    PATHS = ("/healthz", "/readyz", "/metrics")

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.halt = url, threading.Event()
        self.ms: dict[str, list[float]] = {p: [] for p in self.PATHS}

    def run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as http:
            while not self.halt.is_set():
                for path in self.PATHS:
                    start = time.perf_counter()
                    http.get(path)
                    self.ms[path].append((time.perf_counter() - start) * 1e3)
                self.halt.wait(0.1)


def rise_load(server: Server, transport: str, hz: float, args, name: str, deadline_ms: float | None,
              capacity_hz: float) -> dict:  # fmt: skip
    options = [
        "--frames", str(args.frames), "--transport", transport,
        "--server", server.url if transport == "http" else server.zenoh_endpoint,
        "--robots", str(ROBOTS), "--hz", f"{hz:.4f}", "--duration", f"{args.seconds:g}",
        "--warmup", f"{args.warmup:g}", "--timeout", "30", "--capacity", f"{capacity_hz:.3f}", "--quiet",
        "--report", str(args.out / f"{name}.json"), "--plot", str(args.out / f"{name}.png"),
    ]  # fmt: skip
    if deadline_ms is not None:
        options += ["--send-deadline", "--deadline-ms", f"{deadline_ms:.0f}"]
    else:  # the server's budget is the report's and the plot's deadline line, but is not sent
        options += ["--deadline-ms", f"{MAX_WAIT_MS:.0f}"]
    return run_rise_load(options, args.out / f"{name}.json")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", type=Path, help="checkpoint or bundle (default: the golden weights)")
    p.add_argument("--frames", type=Path, default=None, help="recorded frames (default: the shared 1280x720 set)")
    p.add_argument("--transports", nargs="+", choices=("zenoh", "http"), default=["zenoh", "http"])
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds per load level")
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--out", type=Path, default=REPO / "out" / "overload")
    p.add_argument("--levels", nargs="+", choices=LEVELS, default=list(LEVELS), help="load levels to run")
    p.add_argument("--serve-args", default="", help="extra rise-serve options, e.g. '--threads 1'")
    p.add_argument(
        "--deadline-ms",
        type=float,
        help="every request's deadline_ms instead of BUDGET x S1: to compare two servers at the same promise "
        "(a faster S1 otherwise tightens the deadline and with it C)",
    )
    args = p.parse_args()
    args.frames = args.frames or default_frames()
    args.out.mkdir(parents=True, exist_ok=True)
    recorded = RecordedFrames(args.frames)
    frames = [recorded.frame(i) for i in recorded.indices[:4]]
    print(cpu_line())
    checkpoint = args.ckpt or golden_checkpoint(Path("/tmp/rise-bench/golden.ckpt"))
    server = Server(checkpoint, *args.serve_args.split(), log=args.out / "server.log")
    print(f"rise-serve {args.serve_args or '(defaults)'}")
    rows = []
    try:
        for transport in args.transports:
            s1 = batch1_ms(server, transport, frames)
            deadline = args.deadline_ms or BUDGET * s1
            saturated = capacity(server, transport, frames, SATURATION_DEADLINE_MS, args.seconds)
            c = capacity(server, transport, frames, deadline, args.seconds)
            print(f"{transport}: S1 {s1:.0f} ms, deadline_ms {deadline:.0f}, C_sat {saturated:.2f} frames/s, "
                  f"C {c:.2f} frames/s within deadline_ms", flush=True)  # fmt: skip
            if c <= 0:  # nothing answered within the budget: the machine is slower than its own S1 now
                print(f"  {transport}: no request answered within {deadline:.0f} ms in {args.seconds:g} s; skipped")
                continue
            levels = {"2C-deadline": (2, deadline), "4C-deadline": (4, deadline), "4C-max-wait": (4, None)}
            for level in args.levels:
                factor, budget = levels[level]
                name = f"{transport}-{level}"
                late_before = late_answers(server)
                probe = HealthProbe(server.url)
                probe.start()
                result = rise_load(server, transport, factor * saturated / ROBOTS, args, name, budget, c)
                probe.halt.set()
                probe.join()
                result["late_answers"] = late_answers(server) - late_before
                rows.append((transport, s1, c, saturated, factor, budget, result, probe.ms))
                print(f"  {name}: goodput {result['goodput_hz']:.2f}/s", flush=True)
    finally:
        server.stop()
    print(
        "\n| transport | offered | request budget | goodput /s | goodput / C | goodput / C_sat | answered p50 ms "
        "| answered p99 ms | p99 / 2 S1 | late (server) | refused | refusal p50 / p99 ms | other errors "
        "| health p99 ms (healthz / readyz / metrics) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for transport, s1, c, saturated, factor, budget, r, health in rows:
        lat = r["latency_ms"] or {"p50": float("nan"), "p99": float("nan")}
        refusal = f"{r['refusal_ms']['p50']:.1f} / {r['refusal_ms']['p99']:.1f}" if r["refusal_ms"] else "-"
        others = ", ".join(f"{k} {v}" for k, v in r["errors"].items() if k != "overloaded") or "0"
        probes = " / ".join(f"{percentile(v, 99):.1f}" if v else "-" for v in health.values())
        budget_text = f"deadline_ms {budget:.0f}" if budget else f"--max-wait-ms {MAX_WAIT_MS:.0f}"
        print(f"| {transport} (S1 {s1:.0f} ms, C {c:.2f}/s, C_sat {saturated:.2f}/s) | {factor} C_sat = "
              f"{r['offered_rate_hz']:.1f}/s | {budget_text} | {r['goodput_hz']:.2f} | {r['goodput_hz'] / c:.2f} "
              f"| {r['goodput_hz'] / saturated:.2f} | {lat['p50']:.0f} | {lat['p99']:.0f} "
              f"| {lat['p99'] / (2 * s1):.2f} | {r['late_answers']:.0f} of {r['ok']} | {r['refused']} | {refusal} "
              f"| {others} | {probes} |")  # fmt: skip
    print(f"\nreports and plots: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
