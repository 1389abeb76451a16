"""The rise-load sweep for docs/benchmarks.md: robots x rate x transport against one server.

Starts rise-serve (the demo model, or --ckpt) on free loopback ports, waits until it is ready,
then runs `rise-load --robots 1 2 4 8` once per (transport, rate), writing
OUT/<transport>-<rate>hz.{json,png} (OUT defaults to out/load-sweep/, which git ignores),
and finally OUT/summary.md: the goodput / refusals / answered-latency table and the exact commands, ready to
paste into docs/benchmarks.md (copy the plots you reference next to it).

    python bench/load_sweep.py                          # demo model, full sweep (~25 min)
    python bench/load_sweep.py --ckpt policy_last.ckpt --out /tmp/load
    python bench/load_sweep.py --robots 1 2 --hz 5 --duration 3 --warmup 1   # a quick check

The server keeps its defaults (queue 32, max batch 8, max delay 5 ms): the sweep measures
what a user gets out of the box. rise-load waits for every reply before the next robot
count, so one configuration's backlog does not leak into the next.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

from common import REPO, Server, default_frames


def table(rows: list[tuple[str, dict]]) -> str:
    lines = [
        "| transport | Hz per robot | robots | offered req/s | goodput ok/s | refused | refusal p99 ms "
        "| answered p50 ms | answered p99 ms | other errors | deadline misses |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for transport, r in rows:
        lat = r["latency_ms"]
        p50, p99 = (f"{lat['p50']:.0f}", f"{lat['p99']:.0f}") if lat else ("-", "-")
        errors = ", ".join(f"{code} {n}" for code, n in r["errors"].items() if code != "overloaded") or "0"
        refusal = f"{r['refusal_ms']['p99']:.0f}" if r["refusal_ms"] else "-"
        lines.append(
            f"| {transport} | {r['hz']:g} | {r['robots']} | {r['offered_rate_hz']:.0f} | {r['goodput_hz']:.2f} "
            f"| {r['refused']} | {refusal} | {p50} | {p99} | {errors} | {r['deadline_misses']} of {r['sent']} |"
        )
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", type=Path, help="checkpoint or bundle to serve (default: the untrained demo model)")
    p.add_argument("--frames", type=Path, help="recorded frames (default: shared/data/rgbd/anygrasp_tracking_1280x720)")
    p.add_argument("--out", type=Path, default=REPO / "out" / "load-sweep", help="where results go")
    p.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--hz", type=float, nargs="+", default=[5.0, 10.0])
    p.add_argument("--transports", nargs="+", choices=("http", "zenoh"), default=["http", "zenoh"])
    p.add_argument("--duration", type=float, default=20.0, help="measured seconds per robot count")
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--ready-timeout", type=float, default=1800, help="seconds to wait for the server (first export)")
    args = p.parse_args()
    frames = args.frames or default_frames()
    args.out.mkdir(parents=True, exist_ok=True)
    server = Server(args.ckpt, log=args.out / "server.log", ready_timeout=args.ready_timeout)
    url, endpoint = server.url, server.zenoh_endpoint
    rows, commands, failed = [], [], 0
    try:
        for transport in args.transports:
            for hz in args.hz:
                name = f"{transport}-{hz:g}hz"
                options = [
                    "--frames", str(frames), "--transport", transport,
                    "--server", url if transport == "http" else endpoint,
                    "--robots", *map(str, args.robots), "--hz", f"{hz:g}",
                    "--duration", f"{args.duration:g}", "--warmup", f"{args.warmup:g}",
                    "--report", str(args.out / f"{name}.json"), "--plot", str(args.out / f"{name}.png"),
                ]  # fmt: skip
                commands.append(shlex.join(["rise-load", *options]))
                print(f"\n== {commands[-1]}", flush=True)
                done = subprocess.run([sys.executable, "-m", "rise_serve.client.loadtest.cli", *options])
                if done.returncode != 0:
                    failed += 1
                    print(f"rise-load exited with {done.returncode} for {name}", file=sys.stderr)
                    continue
                report = json.loads((args.out / f"{name}.json").read_text())
                rows += [(transport, r) for r in report["results"]]
    finally:
        server.stop()
    model = args.ckpt.name if args.ckpt else "demo model (untrained weights)"
    summary = [
        f"# rise-load sweep: {model}",
        "",
        "Server: `rise-serve` defaults (queue 32, max batch 8, max delay 5 ms), on the same machine.",
        f"Frames: `{frames}`. Each robot count: {args.warmup:g} s warm-up, {args.duration:g} s measured.",
        "",
        table(rows),
        "",
        "Commands (the server was started by bench/load_sweep.py on free loopback ports):",
        "",
        "```bash",
        *commands,
        "```",
    ]
    (args.out / "summary.md").write_text("\n".join(summary) + "\n")
    print(f"\n{table(rows)}\n\nsummary: {args.out / 'summary.md'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
