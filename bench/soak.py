"""Soak: robots driven by the real RiseClient at about 70 % of capacity for 10 minutes.

    python bench/soak.py [--minutes 10] [--load 0.7] [--transport zenoh]

Capacity C is measured first (bench/overload.py's closed loop, no deadline). Each robot is a
RiseClient with a SimulatedArm whose step() is called at 10 Hz with recorded frames; the
client decides when to ask for a chunk (its own request pattern: when less than
request_horizon_s of actions remain), so the number of robots is chosen from the rate one
robot asks at, measured in a short calibration. Every request goes through a counting
transport: a reply of any kind (a chunk or a structured error) is an answer; a transport
failure or timeout is a lost reply. The server's resident memory (VmRSS) is sampled every
10 s. Goals (issue 11): zero lost replies, RSS growth < 5 % (from the end of the first minute
to the end), latency flat (answered p50 / p99 per minute).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

from overload import capacity

from common import Server, cpu_line, default_frames, golden_checkpoint, percentile
from rise_serve.client.arm import SimulatedArm
from rise_serve.client.config import ClientConfig
from rise_serve.client.rise_client import RiseClient, make_transport
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import RequestHints, Transport, TransportError
from rise_serve.protocol.wire import ErrorReply, decode_reply

PREFIX = "rise/golden"


class Counting:
    """A transport that records every infer call: when, how long, and how it ended."""

    def __init__(self, inner: Transport, log: list[tuple[float, float, str]], lock: threading.Lock):
        self.inner, self.log, self.lock = inner, log, lock

    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes:
        start = time.monotonic()
        try:
            body = self.inner.infer(payload, timeout, hints)
        except TransportError:
            self._record(start, "lost")
            raise
        reply = decode_reply(body)
        self._record(start, reply.code.value if isinstance(reply, ErrorReply) else "ok")
        return body

    def _record(self, start: float, outcome: str) -> None:
        with self.lock:
            self.log.append((start, (time.monotonic() - start) * 1e3, outcome))

    def metadata(self, timeout: float) -> bytes:
        return self.inner.metadata(timeout)

    def close(self) -> None:
        self.inner.close()


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def drive(robots: int, seconds: float, server: Server, frames: list, transport: str, rss: list | None = None):
    """Run `robots` RiseClients for `seconds`; returns the request log [(start, ms, outcome)]."""
    log: list[tuple[float, float, str]] = []
    lock = threading.Lock()
    endpoint = server.zenoh_endpoint if transport == "zenoh" else server.url
    halt = threading.Event()

    def robot(i: int) -> None:
        config = ClientConfig(transport=transport, endpoint=endpoint, key_prefix=PREFIX, robot_id=f"soak-{i}")
        client = RiseClient(
            config, arm=SimulatedArm(), transport_factory=lambda c: Counting(make_transport(c), log, lock)
        )
        k = i * 7
        try:
            while not halt.is_set():
                tick = time.monotonic()
                client.step(frames[k % len(frames)])
                k += 1
                halt.wait(max(0.0, 0.1 - (time.monotonic() - tick)))
        finally:
            client.close()

    threads = [threading.Thread(target=robot, args=(i,), daemon=True) for i in range(robots)]
    for t in threads:
        t.start()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if rss is not None:
            rss.append((time.monotonic(), rss_kib(server.process.pid)))
        halt.wait(min(10.0, max(0.0, end - time.monotonic())))
    halt.set()
    for t in threads:
        t.join(30)
    return log


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", type=Path)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--load", type=float, default=0.7, help="target fraction of capacity")
    p.add_argument("--transport", choices=("zenoh", "http"), default="zenoh")
    args = p.parse_args()
    print(cpu_line())
    recorded = RecordedFrames(default_frames())
    frames = [recorded.frame(i) for i in recorded.indices]
    server = Server(args.ckpt or golden_checkpoint(Path("/tmp/rise-bench/golden.ckpt")),
                    log=Path("/tmp/rise-bench/soak-server.log"))  # fmt: skip
    try:
        c = capacity(server, args.transport, frames[:4], 600_000, 20.0)
        calibration = drive(1, 30.0, server, frames, args.transport)
        per_robot = len(calibration) / 30.0
        robots = max(1, round(args.load * c / per_robot))
        print(f"capacity C {c:.2f}/s; one RiseClient asks {per_robot:.2f}/s; {robots} robots", flush=True)
        rss: list[tuple[float, int]] = []
        started = time.monotonic()
        log = drive(robots, args.minutes * 60, server, frames, args.transport, rss)
    finally:
        server.stop()
    offered = len(log) / (args.minutes * 60)
    outcomes = {o: sum(1 for *_, x in log if x == o) for o in sorted({x for *_, x in log})}
    print(f"\n{robots} robots, {len(log)} requests ({offered:.2f}/s = {offered / c:.0%} of C {c:.2f}/s): {outcomes}")
    print(f"lost replies: {outcomes.get('lost', 0)}")
    after_first = [kib for t, kib in rss if t - started >= 60] or [rss[-1][1]]
    print(f"server RSS: {rss[0][1] / 1024:.0f} MiB at start, {after_first[0] / 1024:.0f} MiB after 1 min, "
          f"{rss[-1][1] / 1024:.0f} MiB at the end: growth {(rss[-1][1] / after_first[0] - 1):+.1%} "
          f"(max {max(k for _, k in rss) / 1024:.0f} MiB)")  # fmt: skip
    print("\n| minute | requests | answered ok | refused | answered p50 ms | answered p99 ms |")
    print("|---|---|---|---|---|---|")
    for minute in range(int(args.minutes)):
        window = [(ms, o) for t, ms, o in log if minute <= (t - started) / 60 < minute + 1]
        ok = [ms for ms, o in window if o == "ok"]
        refused = sum(1 for _, o in window if o == "overloaded")
        p50 = f"{statistics.median(ok):.0f}" if ok else "-"
        p99 = f"{percentile(ok, 99):.0f}" if ok else "-"
        print(f"| {minute + 1} | {len(window)} | {len(ok)} | {refused} | {p50} | {p99} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
