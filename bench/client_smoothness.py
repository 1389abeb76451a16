"""Does the arm keep moving? RiseClient at its defaults against a real rise-serve, with injected latency.

    python bench/client_smoothness.py [--seconds 30] [--latency-ms 0 200 500 800] [--ckpt CKPT]

One rise-serve (the demo model unless --ckpt) on loopback; for each transport and injected
round-trip latency a RiseClient drives a SimulatedArm at 10 Hz with real recorded 1280x720
frames, stamped when read (capture_time 0). The latency is added inside the client's transport
path: half before the request, half after the reply, each half with exponential jitter (mean
2.5 ms + 2.5 % of the latency, so 5 ms + 5 % per round trip), so the client only sees a slower
network.

Two configurations run back to back in each cell: the defaults, and the timing main shipped
made explicit (request_horizon_s=1.0, max_action_age_s=1.0, one request at a time) as the
baseline. Counted from the first move: moves, holds, the share of ticks that moved and the
longest run of holds. step() latency (median, p99, max) is the control loop's own cost with a
live transport, the server running on the same two cores; "waited" counts the steps during
which the control thread went to sleep (a voluntary context switch: it waited for the GIL or a
lock held by the request threads), with the longest of them.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import random
import resource
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import BENCH_PREFIX, Server, cpu_flags, default_frames, percentile
from rise_serve.client import RecordedFrames
from rise_serve.client.arm import SimulatedArm
from rise_serve.client.config import ClientConfig
from rise_serve.client.rise_client import RiseClient, make_transport
from rise_serve.client.safety import SafetyConfig
from rise_serve.protocol.calibration import Calibration
from rise_serve.protocol.transport import RequestHints, Transport

# a camera 0.9 m above the table looking straight down (as in tests/test_rise_client.py)
LOOKING_DOWN = np.array([[1.0, 0, 0, 0.5], [0, -1, 0, 0], [0, 0, -1, 0.9], [0, 0, 0, 1]])
OLD_TIMING = {"request_horizon_s": 1.0, "max_in_flight": 1, "safety": SafetyConfig(max_action_age_s=1.0)}


class DelayedTransport:
    """A real transport with an injected round-trip delay (half each way, exponential jitter)."""

    def __init__(self, inner: Transport, delay_s: float, seed: int):
        self.inner, self.delay_s = inner, delay_s
        self._random = random.Random(seed)
        self._lock = threading.Lock()

    def _one_way(self) -> float:
        with self._lock:
            jitter = self._random.expovariate(1.0 / (0.0025 + 0.025 * self.delay_s))
        return self.delay_s / 2 + jitter

    def infer(self, payload: bytes, timeout: float, hints: RequestHints | None = None) -> bytes:
        time.sleep(self._one_way())
        reply = self.inner.infer(payload, timeout, hints)
        time.sleep(self._one_way())
        return reply

    def metadata(self, timeout: float) -> bytes:
        return self.inner.metadata(timeout)

    def close(self) -> None:
        self.inner.close()


@dataclass
class Run:
    kinds: list[bool] = field(default_factory=list)  # True: moved
    step_ms: list[float] = field(default_factory=list)  # wall time of each step()
    waited: list[bool] = field(default_factory=list)  # the thread slept in step(): the GIL or a lock was taken
    preempted: list[bool] = field(default_factory=list)  # another process took the CPU during step()
    collected: list[bool] = field(default_factory=list)  # a garbage collection (any thread) began during step()
    round_trips_ms: list[float] = field(default_factory=list)
    most_in_flight: int = 0

    def after_first_move(self) -> list[bool]:
        return self.kinds[self.kinds.index(True) :] if True in self.kinds else []

    def steps(self, waited: bool | None = None, preempted: bool | None = None) -> list[float]:
        """Step times, optionally only those that did (True) or did not (False) wait / get preempted."""
        return [
            ms
            for ms, w, p in zip(self.step_ms, self.waited, self.preempted, strict=True)
            if (waited is None or w == waited) and (preempted is None or p == preempted)
        ]

    def longest_hold(self) -> int:
        runs = [len(list(g)) for moved, g in itertools.groupby(self.after_first_move()) if not moved]
        return max(runs, default=0)


class CollectionCounter:
    """Counts the process's garbage collections (any thread, any generation) through gc.callbacks."""

    def __init__(self) -> None:
        self.started = 0

    def __call__(self, phase: str, info: dict) -> None:
        self.started += phase == "start"

    def __enter__(self) -> CollectionCounter:
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        gc.callbacks.remove(self)


def drive(config: ClientConfig, delay_s: float, frames: list, seconds: float, seed: int) -> Run:
    run = Run()
    with CollectionCounter() as collections:
        _drive(run, collections, config, delay_s, frames, seconds, seed)
    return run


def _drive(
    run: Run,
    collections: CollectionCounter,
    config: ClientConfig,
    delay_s: float,
    frames: list,
    seconds: float,
    seed: int,
) -> None:
    factory = lambda c: DelayedTransport(make_transport(c), delay_s, seed)  # noqa: E731
    with RiseClient(config, arm=SimulatedArm(), transport_factory=factory) as client:
        period, start = 0.1, time.monotonic()
        last_status = None
        for tick in itertools.count():
            if time.monotonic() - start >= seconds:
                break
            frame = frames[tick % len(frames)]
            gcs, before = collections.started, resource.getrusage(resource.RUSAGE_THREAD)
            t0 = time.perf_counter_ns()
            command = client.step(frame)
            t1, after = time.perf_counter_ns(), resource.getrusage(resource.RUSAGE_THREAD)
            run.step_ms.append((t1 - t0) / 1e6)
            run.waited.append(after.ru_nvcsw > before.ru_nvcsw)
            run.preempted.append(after.ru_nivcsw > before.ru_nivcsw)
            run.collected.append(collections.started > gcs)
            run.kinds.append(command.is_move)
            run.most_in_flight = max(run.most_in_flight, client.requests_in_flight)
            status = client.status
            if status is not last_status and status.round_trip_ms is not None and status.error is None:
                run.round_trips_ms.append(status.round_trip_ms)
            last_status = status
            time.sleep(max(0.0, start + (tick + 1) * period - time.monotonic()))


def step_summary(ms: list[float]) -> str:
    return f"{np.median(ms):.3f} / {percentile(ms, 99):.3f} / {max(ms):.3f}"


def count_summary(ms: list[float]) -> str:
    return f"{len(ms)} ({max(ms):.2f})" if ms else "0"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0, help="control loop length per cell (default 30)")
    p.add_argument("--latency-ms", type=float, nargs="+", default=[0, 200, 500, 800], help="injected round trip")
    p.add_argument("--transports", nargs="+", default=["zenoh", "http"])
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint or bundle (default: the demo model)")
    p.add_argument("--frames", type=Path, default=None, help="recorded frames (default: the shared anygrasp set)")
    p.add_argument("--no-baseline", action="store_true", help="skip the old-timing baseline runs")
    args = p.parse_args()

    recorded = RecordedFrames(args.frames or default_frames())
    frames = [recorded.frame(i) for i in recorded.indices[:6]]
    frames = [type(f)(f.color, f.depth, f.intrinsics, f.depth_scale) for f in frames]  # capture_time 0: now
    print(f"CPU flags: {cpu_flags()}; {len(frames)} frames {frames[0].width}x{frames[0].height}")
    print("starting rise-serve (a first start exports the model, about a minute) ...", flush=True)
    server = Server(args.ckpt, key_prefix=BENCH_PREFIX)
    configs = [("defaults", {})] + ([] if args.no_baseline else [("old timing", OLD_TIMING)])
    print(
        "\n| transport | injected ms | timing | moves | holds | % moving | longest hold | "
        "round trip p50 / p99 ms | most in flight | step p50 / p99 / max ms | steps that waited (max ms) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    try:
        for transport, delay_ms in itertools.product(args.transports, args.latency_ms):
            for name, overrides in configs:
                endpoint = server.url if transport == "http" else server.zenoh_endpoint
                config = ClientConfig(
                    transport=transport,
                    endpoint=endpoint,
                    key_prefix=BENCH_PREFIX,
                    robot_id=f"bench-{transport}",
                    calibration=Calibration(base_from_camera=LOOKING_DOWN),
                    **overrides,
                )
                run = drive(config, delay_ms / 1e3, frames, args.seconds, seed=int(delay_ms))
                kinds = run.after_first_move()
                moves = sum(kinds)
                rtt = run.round_trips_ms or [float("nan")]
                print(
                    f"| {transport} | {delay_ms:.0f} | {name} | {moves} | {len(kinds) - moves} | "
                    f"{100 * moves / max(1, len(kinds)):.1f} | {run.longest_hold()} | "
                    f"{np.median(rtt):.0f} / {percentile(rtt, 99):.0f} | {run.most_in_flight} | "
                    f"{step_summary(run.step_ms)} | {count_summary(run.steps(waited=True))} |",
                    flush=True,
                )
    finally:
        server.stop()


if __name__ == "__main__":
    main()
