"""A scripted expert for the pick task: reach above the red block, descend, close, lift.

It reads the true block pose from the world (privileged information the policy never
gets) and commands one pose per control tick, at bounded speeds, from where the arm is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...protocol.options import option
from ...protocol.rotation import rotation_angle, slerp
from ..actions import Command
from .geometry import rot_z, wrap_quarter_turn, yaw_of
from .scene import READY_ROTATION
from .world import Tabletop

PHASES = ("approach", "descend", "close", "lift", "hold", "done")


@dataclass(frozen=True)
class ExpertConfig:
    speed: float = option("approach speed, metres per second", 0.15)
    descend_speed: float = option("descent speed, metres per second", 0.08)
    lift_speed: float = option("lift speed, metres per second", 0.1)
    turn_speed: float = option("rotation speed, radians per second", 1.0)
    hover_m: float = option("height of the TCP above the table before descending, metres", 0.10)
    grasp_below_centre_m: float = option("the fingertips close this far below the block centre, metres", 0.005)
    lift_to_m: float = option("TCP height at the end of the lift, metres", 0.17)
    close_timeout_s: float = option("give up waiting for the fingers after this long", 1.0)
    settle_s: float = option("pause between closing and lifting, seconds", 0.2)
    hold_s: float = option("keep still at the top before the demonstration ends, seconds", 0.5)
    reach_tolerance_m: float = option("a waypoint counts as reached within this distance", 0.002)


class ScriptedExpert:
    def __init__(self, world: Tabletop, config: ExpertConfig = ExpertConfig()):
        self.world, self.config = world, config
        self.phase = "approach"
        self._phase_start = 0.0
        self._grasp_yaw = wrap_quarter_turn(yaw_of(world.target.rotation))
        position, rotation = world.tcp()
        self._position, self._rotation = position.copy(), rotation.copy()
        self._width = world.config.open_width
        self._last_time: float | None = None

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def _goal(self) -> tuple[np.ndarray, np.ndarray, float]:
        c, block = self.config, self.world.target
        grasp_rotation = rot_z(self._grasp_yaw) @ READY_ROTATION
        x, y = block.position[0], block.position[1]
        if self.phase == "approach":
            return np.array([x, y, c.hover_m]), grasp_rotation, c.speed
        if self.phase == "descend":
            z = self.world.config.task.block_size / 2 - c.grasp_below_centre_m
            return np.array([x, y, z]), grasp_rotation, c.descend_speed
        if self.phase in ("lift", "hold", "done"):
            return np.array([self._position[0], self._position[1], c.lift_to_m]), self._rotation, c.lift_speed
        return self._position, self._rotation, 0.0  # close: stay put

    def command(self, t: float) -> Command:
        """The pose for time t (call once per control tick, t increasing)."""
        c = self.config
        dt = 0.0 if self._last_time is None else t - self._last_time
        self._last_time = t
        self._advance_phase(t)
        goal_position, goal_rotation, speed = self._goal()
        step = goal_position - self._position
        distance = float(np.linalg.norm(step))
        reach = speed * dt
        self._position = goal_position.copy() if distance <= reach else self._position + step * (reach / distance)
        angle = float(rotation_angle(self._rotation, goal_rotation))
        turn = c.turn_speed * dt
        self._rotation = goal_rotation.copy() if angle <= turn else slerp(self._rotation, goal_rotation, turn / angle)
        width = 0.0 if self.phase in ("close", "lift", "hold", "done") else self.world.config.open_width
        changed = width != self._width
        self._width = width
        return Command(
            kind="move",
            time=t,
            position=self._position.copy(),
            rotation=self._rotation.copy(),
            width=width,
            gripper_changed=changed,
        )

    def _advance_phase(self, t: float) -> None:
        c = self.config
        goal_position, goal_rotation, _ = self._goal()
        reached = np.linalg.norm(goal_position - self._position) <= c.reach_tolerance_m and rotation_angle(
            goal_rotation, self._rotation
        ) <= np.radians(1.0)
        elapsed = t - self._phase_start
        if self.phase == "close":
            closed = self.world.held is not None or self.world.opening <= 1e-4
            if not (closed and elapsed >= c.settle_s) and elapsed < c.close_timeout_s:
                return
        elif self.phase == "hold":
            if elapsed < c.hold_s:
                return
        elif self.phase == "done" or not reached:
            return
        self.phase = PHASES[PHASES.index(self.phase) + 1]
        self._phase_start = t
