"""Two `--spin` policies side by side at light and moderate load: servers alternating, rise-load robots.

    python bench/spin_ab.py                                   # off vs alone, 1x8, 2x4, 4x2.5 Hz, 3 rounds
    python bench/spin_ab.py --loads 2x3 3x3 4x2 --rounds 3 --transports zenoh http

Each round starts one rise-serve per policy in turn (golden-weight checkpoint, the server's
defaults otherwise) and runs `rise-load --robots R --hz H --duration 12 --warmup 2` against it
for every load, so the two policies see the machine in the same state round by round. Prints
(markdown) the answered-latency median of every run, each round's difference, and the CPU.
Robots below capacity answer every frame, so the median latency is what a policy changes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import Server, cpu_line, default_frames, golden_checkpoint, median, run_rise_load

WORK = Path("/tmp/rise-bench/spin-ab")


def parse_load(text: str) -> tuple[int, float]:
    robots, _, hz = text.partition("x")
    return int(robots), float(hz)


def run_load(server: Server, transport: str, robots: int, hz: float, seconds: float, report: Path) -> float:
    """rise-load against `server`; the answered latency's median, ms."""
    target = server.url if transport == "http" else server.zenoh_endpoint
    args = ["--frames", str(default_frames()), "--transport", transport, "--server", target]
    args += ["--robots", str(robots), "--hz", str(hz), "--duration", str(seconds), "--warmup", "2"]
    args += ["--timeout", "30", "--quiet", "--report", str(report)]
    return float(run_rise_load(args, report)["latency_ms"]["p50"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", nargs=2, default=["off", "alone"], help="the two --spin policies (A, B)")
    p.add_argument("--loads", nargs="+", default=["1x8", "2x4", "4x2.5"], help="ROBOTSxHZ, each robot's rate")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--transports", nargs="+", default=["zenoh"], choices=["zenoh", "http"])
    p.add_argument("--seconds", type=float, default=12.0, help="measured seconds per run (after 2 s of warm-up)")
    p.add_argument("--serve-args", default="", help="more rise-serve flags for both servers")
    args = p.parse_args()
    WORK.mkdir(parents=True, exist_ok=True)
    ckpt = golden_checkpoint(WORK.parent / "golden.ckpt")
    loads = [parse_load(text) for text in args.loads]
    print(cpu_line(), flush=True)
    p50: dict[tuple[str, str, int, float], list[float]] = {}
    for round_ in range(args.rounds):
        for policy in args.policies:
            server = Server(ckpt, "--spin", policy, *args.serve_args.split(), log=WORK / f"server-{policy}.log")
            try:
                for transport in args.transports:
                    for robots, hz in loads:
                        report = WORK / f"{policy}-{transport}-{robots}x{hz}-{round_}.json"
                        ms = run_load(server, transport, robots, hz, args.seconds, report)
                        p50.setdefault((policy, transport, robots, hz), []).append(ms)
                        print(f"round {round_} {policy} {transport} {robots}x{hz} Hz: p50 {ms:.1f} ms", flush=True)
            finally:
                server.stop()
    a, b = args.policies
    print(f"\n| transport | robots x Hz | {a}: p50 per round, ms | {b}: p50 per round, ms | {b} - {a} per round |")
    print("|---|---|---|---|---|")
    for transport in args.transports:
        for robots, hz in loads:
            first, second = p50[(a, transport, robots, hz)], p50[(b, transport, robots, hz)]
            diffs = [y - x for x, y in zip(first, second, strict=True)]
            cells = [", ".join(f"{v:.1f}" for v in values) for values in (first, second)]
            change = ", ".join(f"{d:+.1f}" for d in diffs) + f" (median {median(diffs):+.1f})"
            print(f"| {transport} | {robots} x {hz:g} | {cells[0]} | {cells[1]} | {change} |")


if __name__ == "__main__":
    main()
