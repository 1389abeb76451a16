"""Closed-loop episodes through the real product path.

Each control tick: render the frame -> RiseClient.step (calibration, ensembling, latency-aware
execution, safety) -> the simulated arm moves -> the world advances. RiseClient talks to a
real rise-serve over Zenoh or HTTP in the background; time is the real monotonic clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..actions import Command
from ..rise_client import RiseClient
from .geometry import yaw_of
from .world import SimArm, SimConfig, Tabletop


class ArmSlot:
    """The arm RiseClient drives, re-pointed at each episode's fresh simulated arm."""

    def __init__(self) -> None:
        self.arm: SimArm | None = None

    def send(self, command: Command) -> None:
        if self.arm is not None:
            self.arm.send(command)

    def current_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        return None if self.arm is None else self.arm.current_pose()


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    duration_s: float
    ticks: int
    holds: int
    late_ticks: int  # ticks that started after their slot (the loop could not keep the rate)
    path: np.ndarray  # [ticks, 3] TCP positions, base frame
    block_start: np.ndarray  # [3] red block centre at the start
    block_yaw: float  # radians
    round_trip_ms: float | None  # median over the episode's replies

    def summary(self) -> dict:
        return {
            "seed": self.seed,
            "success": self.success,
            "duration_s": round(self.duration_s, 3),
            "ticks": self.ticks,
            "holds": self.holds,
            "late_ticks": self.late_ticks,
            "round_trip_ms": None if self.round_trip_ms is None else round(self.round_trip_ms, 1),
        }


def run_episode(
    client: RiseClient,
    slot: ArmSlot,
    sim: SimConfig,
    seed: int,
    control_hz: float = 10.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> EpisodeResult:
    """One episode on layout `seed`: ends on success (the red block lifted) or after episode_s."""
    world = Tabletop(sim, seed)
    block_start, block_yaw = world.target.position.copy(), yaw_of(world.target.rotation)
    slot.arm = world.arm
    client.reset()
    period = 1.0 / control_hz
    start = clock()
    next_tick = start
    path: list[np.ndarray] = []
    round_trips: list[float] = []
    ticks = holds = late = 0
    try:
        while True:
            now = clock()
            world.advance(now)
            if world.success or now - start >= sim.task.episode_s:
                break
            command = client.step(world.render(capture_time=now))
            holds += not command.is_move
            rtt = client.status.round_trip_ms
            if rtt is not None and (not round_trips or rtt != round_trips[-1]):
                round_trips.append(rtt)
            path.append(world.tcp()[0])
            ticks += 1
            next_tick += period
            delay = next_tick - clock()
            if delay > 0:
                sleep(delay)
            else:
                late += 1
                next_tick = clock()  # behind schedule: carry on from now rather than bunch ticks up
    finally:
        slot.arm = None
    return EpisodeResult(
        seed=seed,
        success=world.success,
        duration_s=clock() - start,
        ticks=ticks,
        holds=holds,
        late_ticks=late,
        path=np.array(path).reshape(-1, 3),
        block_start=block_start,
        block_yaw=block_yaw,
        round_trip_ms=float(np.median(round_trips)) if round_trips else None,
    )
