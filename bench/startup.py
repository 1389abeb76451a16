"""Restart time of rise-serve from a cached bundle: this tree against a baseline commit, alternating.

    python bench/startup.py --baseline main --runs 3 [--ckpt CKPT]

For each start: when HTTP first answers (any answer), when Zenoh first gives a structured
reply to an infer query, and when /readyz turns 200. The bundle is exported into the cache
before timing (both trees use the same cache), and this tree's first start (which writes ONNX
Runtime's optimised graphs) is reported apart from its later, cached starts. Then where this
tree's time goes, from its own log line ("bundle and imports, pipeline, warm-up"), plus the
import of the pipeline's modules on their own. Times are seconds from process launch.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from common import baseline_tree, cpu_line, golden_checkpoint
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.wire import InferRequest, ProtocolError, decode_reply, encode_request

BREAKDOWN = re.compile(r"bundle and imports ([\d.]+) s, pipeline ([\d.]+) s, warm-up ([\d.]+) s")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_request() -> bytes:
    frame = RGBD(color=np.zeros((8, 8, 3), np.uint8), depth=np.zeros((8, 8), np.uint16),
                 intrinsics=Intrinsics(8, 8, 4, 4))  # fmt: skip
    return encode_request(InferRequest("startup", "bench", frame, seed=0))


def one_start(ckpt: Path, pythonpath: Path | None, log: Path, timeout: float = 600) -> dict[str, float | None]:
    import zenoh

    from rise_serve.protocol.zenoh_config import zenoh_config

    http, zport = free_port(), free_port()
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    args = [sys.executable, "-m", "rise_serve.server.cli", "--ckpt", str(ckpt), "--http", f"127.0.0.1:{http}",
            "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--log-level", "INFO"]  # fmt: skip
    payload = tiny_request()
    seen: dict[str, float | None] = {"http": None, "zenoh": None, "ready": None}
    session = None
    with log.open("w") as out:
        launched = time.monotonic()
        process = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, env=env)
        try:
            while seen["ready"] is None and time.monotonic() - launched < timeout:
                if process.poll() is not None:
                    raise SystemExit(f"rise-serve exited with {process.returncode}; see {log}")
                now = time.monotonic() - launched
                try:
                    ready = httpx.get(f"http://127.0.0.1:{http}/readyz", timeout=2)
                    seen["http"] = seen["http"] or now
                    if ready.status_code == 200:
                        seen["ready"] = now
                except httpx.HTTPError:
                    pass
                if seen["zenoh"] is None:
                    try:
                        session = session or zenoh.open(zenoh_config("client", connect=[f"tcp/127.0.0.1:{zport}"]))
                        for reply in session.get("rise/golden/infer", payload=payload, timeout=2):
                            sample = reply.ok if reply.ok is not None else reply.err
                            decode_reply(sample.payload.to_bytes())
                            seen["zenoh"] = time.monotonic() - launched
                    except (zenoh.ZError, ProtocolError):
                        pass
                time.sleep(0.05)
        finally:
            if session is not None:
                session.close()
            process.send_signal(signal.SIGTERM)
            process.wait(60)
    found = BREAKDOWN.search(log.read_text())
    if found:
        seen.update(zip(("bundle_imports", "pipeline", "warm_up"), map(float, found.groups()), strict=True))
    return seen


def import_seconds(pythonpath: Path | None) -> float:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    code = "import rise_serve.export.runtime, rise_serve.export.parity, rise_serve.server.app"
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    return time.perf_counter() - start


def med(runs: list[dict], key: str) -> str:
    values = [r[key] for r in runs if r.get(key) is not None]
    return f"{statistics.median(values):.1f}" if values else "-"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", default="main", help="git ref to compare with (default %(default)s)")
    p.add_argument("--runs", type=int, default=3, help="starts per tree (default %(default)s)")
    p.add_argument("--ckpt", type=Path, help="checkpoint (default: the golden weights); its prefix must be rise/golden")
    args = p.parse_args()
    ckpt = args.ckpt or golden_checkpoint(Path("/tmp/rise-bench/golden.ckpt"))
    print(cpu_line())
    with tempfile.TemporaryDirectory() as tmp:
        logs = Path(tmp)
        base = baseline_tree(args.baseline, logs / "baseline")
        print("exporting (once) and this tree's first start, which writes the optimised graphs ...", flush=True)
        first = one_start(ckpt, None, logs / "first.log")
        before, after = [], []
        for i in range(args.runs):
            before.append(one_start(ckpt, base, logs / f"base-{i}.log"))
            after.append(one_start(ckpt, None, logs / f"tree-{i}.log"))
            print(f"run {i + 1}/{args.runs}: {args.baseline} ready {before[-1]['ready']:.1f} s, "
                  f"this tree ready {after[-1]['ready']:.1f} s", flush=True)  # fmt: skip
        imports = [import_seconds(None) for _ in range(args.runs)]
    print(f"\n| start | first HTTP answer s | first structured Zenoh reply s | ready s |  (median of {args.runs})")
    print("|---|---|---|---|")
    for name, runs in ((f"{args.baseline}", before), ("this tree, first start", [first]), ("this tree", after)):
        print(f"| {name} | {med(runs, 'http')} | {med(runs, 'zenoh')} | {med(runs, 'ready')} |")
    print("\nWhere this tree's restart goes (its own log; medians):\n")
    print(
        "| process start + imports of the pipeline modules alone | bundle (hashes) and imports | pipeline "
        "(encoder, ONNX sessions) | warm-up (batch 1 and 2) |"
    )
    print("|---|---|---|---|")
    print(f"| {statistics.median(imports):.1f} | {med(after, 'bundle_imports')} | {med(after, 'pipeline')} | "
          f"{med(after, 'warm_up')} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
