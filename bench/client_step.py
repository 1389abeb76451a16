"""Overhead of RiseClient.step(): in isolation, and with a live transport busy beside it.

    python bench/client_step.py [--steps 2000] [--chunks 3]
    python bench/client_step.py --live [--seconds 30] [--ckpt CKPT] [--split-cores]

Isolated: chunks are placed in the client's buffer directly, as the request thread would, so
the timing covers exactly what runs on the control loop: ensembling, the safety filter and the
(simulated) arm. The request horizon is set so that no request is triggered.

--live: RiseClient at its defaults drives a SimulatedArm at 10 Hz against a real rise-serve
(the demo model unless --ckpt) with real 1280x720 frames, over both transports (--old-encoder:
also with the request encoder as it was, each image copied to bytes, then msgpack.packb of the
whole message). The first row is the same-run baseline: step() at the same 10 Hz spacing with
chunks placed directly and no transport, i.e. what a tick costs on this machine when it runs
from cold caches after a 100 ms sleep. Each step() is classified by the control thread's context
switches during it (getrusage): it waited (a voluntary switch: the GIL or a lock was held by a
request thread), it was preempted (an involuntary switch: another process, the server among
them, took the CPU), and whether a garbage collection began during it (gc.callbacks).
--split-cores pins the server to core 1 and this process to core 0, as if the server ran on
another machine.
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import time
from pathlib import Path

import msgpack
import numpy as np

from common import BENCH_PREFIX, Server, cpu_flags, default_frames, percentile
from rise_serve.client import RecordedFrames, policy_client
from rise_serve.client.arm import SimulatedArm
from rise_serve.client.config import ClientConfig
from rise_serve.client.ensemble import available_modes
from rise_serve.client.execution import timed_chunk
from rise_serve.client.rise_client import RiseClient
from rise_serve.client.safety import SafetyConfig
from rise_serve.protocol import wire
from rise_serve.protocol.calibration import Calibration
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.request_body import RequestBody
from rise_serve.protocol.rotation import matrix_to_rot6d, quaternion_to_matrix
from rise_serve.protocol.wire import ActionChunk


def fake_chunk(rng: np.random.Generator) -> ActionChunk:
    rotations = quaternion_to_matrix(rng.standard_normal((20, 4)) * 0.05 + np.array([1.0, 0, 0, 0]))
    actions = np.concatenate(
        [
            rng.uniform(-0.1, 0.1, (20, 3)) + np.array([0.0, 0.0, 0.5]),
            matrix_to_rot6d(rotations),
            rng.uniform(0, 0.08, (20, 1)),
        ],
        axis=1,
    ).astype(np.float32)
    return ActionChunk("bench", "bench", actions, tuple("x" * 10))


def measure(mode: str, steps: int, chunks: int, period_s: float = 0.0) -> list[float]:
    """step() times (ms) with chunks placed in the buffer directly; period_s > 0 spaces the steps
    like a control loop (sleeping between them), 0 runs them back to back."""
    config = ClientConfig(
        transport="http",
        endpoint="http://127.0.0.1:9",
        ensemble=mode,
        request_horizon_s=1e-6,
        action_dt_s=1.0,
        safety=SafetyConfig(max_action_age_s=1e9),
    )
    client = RiseClient(config, arm=SimulatedArm())
    rng = np.random.default_rng(0)
    now = time.monotonic()
    span = max(20.0, 2 * steps * period_s)  # the chunks outlast the run
    for i in range(chunks):  # overlapping chunks, 1 s apart
        chunk = timed_chunk(fake_chunk(rng), now - i, now, span / 20, Calibration())
        client._buffer.add(chunk, now - 5)
    frame = RGBD(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint16), Intrinsics(1, 1, 2, 2))
    durations = []
    for _ in range(steps):
        start = time.perf_counter()
        command = client.step(frame)
        durations.append((time.perf_counter() - start) * 1e3)
        assert command.is_move, command.reason
        if period_s:
            time.sleep(period_s)
    client.close()
    return durations


def summary(durations: list[float]) -> tuple[float, float, float]:
    return float(np.median(durations)), percentile(durations, 99), max(durations)


def isolated(args: argparse.Namespace) -> None:
    print(f"| mode | median ms | p99 ms | max ms |   ({args.chunks} overlapping chunks, {args.steps} steps)")
    print("|---|---|---|---|")
    for mode in available_modes():
        med, p99, worst = summary(measure(mode, args.steps, args.chunks))
        print(f"| {mode} | {med:.3f} | {p99:.3f} | {worst:.3f} |")


def encode_before(request: wire.InferRequest, color: str = "raw", depth: str = "raw") -> bytes:
    """The request encoder as it was: each image copied to bytes, the whole message through msgpack."""
    message = wire.request_message(request, color, depth)
    for key in ("color", "depth"):
        message[key]["data"] = bytes(message[key]["data"])
    return msgpack.packb(message, use_bin_type=True)


def live(args: argparse.Namespace) -> None:
    from client_smoothness import LOOKING_DOWN, count_summary, drive, step_summary

    encoders = {"copy + msgpack.packb (before)": encode_before, "joined once (shipped)": wire.encode_request}
    recorded = RecordedFrames(args.frames or default_frames())
    first = recorded.frame(recorded.indices[0])
    print(f"CPU flags: {cpu_flags()}; {first.width}x{first.height} frames, {args.seconds:g} s per row")
    # measured before anything else allocates: whether fresh multi-MiB buffers page-fault depends on
    # the allocator's state (loading more frames first can hide it)
    request = wire.InferRequest("bench", "bench", first)
    print("\n| request encoder | encode ms median / max (the GIL is held throughout) | page faults per request |")
    print("|---|---|---|")
    for name, encoder in encoders.items():
        times, faults = [], []
        for _ in range(20):
            faults_before, start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
            encoder(request)
            times.append((time.perf_counter() - start) * 1e3)
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults_before)
        print(f"| {name} | {np.median(times):.2f} / {max(times):.2f} | {np.median(faults):.0f} |")
    frames = [recorded.frame(i) for i in recorded.indices[:6]]
    frames = [RGBD(f.color, f.depth, f.intrinsics, f.depth_scale) for f in frames]  # stamped on arrival
    if args.split_cores:
        # the robot PC and the inference box are separate machines; here they get separate cores, so the
        # server's compute threads cannot take the control loop's CPU (the client's own transport threads,
        # started after this, share core 0 with the control loop as they would on a robot PC)
        server = Server(args.ckpt, "--threads", "1", nice=args.nice_server, key_prefix=BENCH_PREFIX, cpus="1")
        os.sched_setaffinity(0, {0})
        placement = "rise-serve pinned to core 1 (--threads 1), this process to core 0"
    else:
        server = Server(args.ckpt, nice=args.nice_server, key_prefix=BENCH_PREFIX)
        placement = "rise-serve and this process share both cores"
    if args.gc_freeze:
        gc.freeze()  # what docs/client.md advises once a robot program has set up
    print(f"\n{placement}; rise-serve at nice {args.nice_server}; gc.freeze(): {args.gc_freeze}")
    print(
        "\n| transport | request encoder | ticks | step p50 / p99 / max ms | undisturbed steps p99 ms | "
        "steps that waited for the GIL or a lock (max ms) | steps preempted by other processes (max ms) | "
        "steps during a garbage collection (max ms) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    ticks = round(args.seconds * 10)
    floor = measure("rise-act", ticks, 3, period_s=0.1)
    print(f"| none: chunks placed directly, 10 Hz | - | {ticks} | {step_summary(floor)} | - | - | - | - |", flush=True)
    encoders = {"shipped (parts: HTTP streams them, Zenoh joins them)": wire.encode_request_body}
    if args.old_encoder:
        encoders = {"copy + msgpack.packb (before)": lambda *a: RequestBody((encode_before(*a),)), **encoders}
    try:
        for transport in ("zenoh", "http"):
            for name, encoder in encoders.items():
                policy_client.encode_request_body = encoder
                config = ClientConfig(
                    transport=transport,
                    endpoint=server.url if transport == "http" else server.zenoh_endpoint,
                    key_prefix=BENCH_PREFIX,
                    calibration=Calibration(base_from_camera=LOOKING_DOWN),
                )
                run = drive(config, 0.0, frames, args.seconds, seed=0)
                collected = [ms for ms, c in zip(run.step_ms, run.collected, strict=True) if c]
                print(
                    f"| {transport} | {name} | {len(run.step_ms)} | {step_summary(run.step_ms)} | "
                    f"{percentile(run.steps(waited=False, preempted=False), 99):.3f} | "
                    f"{count_summary(run.steps(waited=True))} | {count_summary(run.steps(preempted=True))} | "
                    f"{count_summary(collected)} |",
                    flush=True,
                )
    finally:
        policy_client.encode_request_body = wire.encode_request_body
        server.stop()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=2000, help="isolated: steps per ensembling mode")
    p.add_argument("--chunks", type=int, default=3, help="isolated: overlapping chunks buffered")
    p.add_argument("--live", action="store_true", help="against a real rise-serve with a live transport")
    p.add_argument("--seconds", type=float, default=30.0, help="live: control loop length per row")
    p.add_argument("--ckpt", type=Path, default=None, help="live: checkpoint or bundle (default: the demo model)")
    p.add_argument("--frames", type=Path, default=None, help="live: recorded frames (default: the shared set)")
    p.add_argument(
        "--nice-server",
        type=int,
        default=0,
        help="live: run rise-serve at this nice level (10: as if it ran elsewhere)",
    )
    p.add_argument(
        "--split-cores",
        action="store_true",
        help="live: pin rise-serve to core 1 and this process to core 0, as if the server ran on another machine",
    )
    p.add_argument("--gc-freeze", action="store_true", help="live: gc.freeze() before the control loops")
    p.add_argument("--old-encoder", action="store_true", help="live: also drive with the request encoder as it was")
    args = p.parse_args()
    live(args) if args.live else isolated(args)


if __name__ == "__main__":
    main()
