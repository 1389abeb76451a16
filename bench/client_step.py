"""Overhead of RiseClient.step() with chunks buffered (no network on the measured path).

    python bench/client_step.py [--steps 2000] [--chunks 3]

Chunks are placed in the client's buffer directly, as the request thread would, so the
timing covers exactly what runs on the control loop: ensembling, the safety filter and the
(simulated) arm. The request horizon is set so that no request is triggered.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common import percentile
from rise_serve.client.arm import SimulatedArm
from rise_serve.client.calibration import Calibration
from rise_serve.client.config import ClientConfig
from rise_serve.client.ensemble import available_modes
from rise_serve.client.execution import timed_chunk
from rise_serve.client.rise_client import RiseClient
from rise_serve.client.rotation import matrix_to_rot6d, quaternion_to_matrix
from rise_serve.client.safety import SafetyConfig
from rise_serve.protocol.frames import RGBD, Intrinsics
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


def measure(mode: str, steps: int, chunks: int) -> tuple[float, float, float]:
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
    for i in range(chunks):  # overlapping chunks, 1 s apart, each covering 20 s
        client._buffer.add(timed_chunk(fake_chunk(rng), now - i, now, 1.0, Calibration()), now - 5)
    frame = RGBD(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint16), Intrinsics(1, 1, 2, 2), capture_time=now)
    durations = []
    for _ in range(steps):
        start = time.perf_counter()
        command = client.step(frame)
        durations.append((time.perf_counter() - start) * 1e3)
        assert command.is_move, command.reason
    client.close()
    return float(np.median(durations)), percentile(durations, 99), max(durations)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--chunks", type=int, default=3)
    args = p.parse_args()
    print(f"| mode | median ms | p99 ms | max ms |   ({args.chunks} overlapping chunks, {args.steps} steps)")
    print("|---|---|---|---|")
    for mode in available_modes():
        med, p99, worst = measure(mode, args.steps, args.chunks)
        print(f"| {mode} | {med:.3f} | {p99:.3f} | {worst:.3f} |")


if __name__ == "__main__":
    main()
