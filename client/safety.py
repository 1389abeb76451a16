"""The last gate before the arm: workspace box, per-tick motion limits, gripper hysteresis, no NaN."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..protocol.options import option
from .actions import Command, Pose, TimedAction
from .tick_math import all_finite, norm, rotation_angle, rows, slerp, vec3

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class SafetyConfig:
    """Defaults are the official RISE safe box (base frame) and gripper threshold."""

    workspace_min: Vec3 = option("base-frame box minimum, metres", (0.2, -0.4, 0.0))
    workspace_max: Vec3 = option("base-frame box maximum, metres", (0.8, 0.4, 0.4))
    margin: float = option("keep this far inside the box, metres (official SAFE_EPS)", 0.002)
    max_step_m: float = option(
        "largest translation per control tick (1 / control_rate_hz), metres; step() called more often "
        "moves proportionally less per call, so the arm is no faster",
        0.03,
    )
    max_step_rad: float = option("largest rotation per control tick, radians (per call likewise)", 0.2)
    gripper_threshold_m: float = option("command the gripper only when the width changes by more (official 2 cm)", 0.02)
    gripper_range: tuple[float, float] = option("physical gripper width range, metres", (0.0, 0.095))
    max_action_age_s: float | None = option(
        "ignore chunks whose frame is older than this (hold instead); None: the chunk's own length, "
        "(actions + action_offset_steps) * action_dt_s",
        None,
    )

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min), np.asarray(self.workspace_max)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi - lo > 2 * self.margin):
            raise ValueError(f"workspace box {self.workspace_min}..{self.workspace_max} is empty after the margin")
        for name in ("max_step_m", "max_step_rad", "gripper_threshold_m", "max_action_age_s"):
            value = getattr(self, name)
            if value is None and name == "max_action_age_s":
                continue
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SafetyConfig.{name} must be a positive number, got {value}")
        if not self.gripper_range[0] < self.gripper_range[1]:
            raise ValueError("gripper_range must be (min, max) with min < max")


class SafetyFilter:
    """Runs on the control thread every tick, so in plain floats (tick_math.py says why)."""

    def __init__(self, config: SafetyConfig):
        self.config = config
        self._lo = tuple(v + config.margin for v in config.workspace_min)
        self._hi = tuple(v - config.margin for v in config.workspace_max)

    def apply(self, action: TimedAction, previous: Command | Pose | None, ticks: float = 1.0) -> Command:
        """A move toward `action` that respects the limits, or a hold if the target is unusable.

        previous: where the arm is taken to be (the last move, or a measured pose); None applies
        only the box. A Pose without a width makes the gripper width a new command. ticks: the
        control ticks since `previous` (at most 1): the step limits are per tick, so a call half a
        tick after the last move may move half as far.
        """
        if not 0.0 <= ticks <= 1.0:
            raise ValueError(f"ticks must lie in [0, 1], got {ticks}")
        max_step_m, max_step_rad = self.config.max_step_m * ticks, self.config.max_step_rad * ticks
        if isinstance(previous, Command) and not previous.is_move:
            raise ValueError("limits are measured from a move or a Pose, not from a hold")
        wanted, rotation = vec3(action.position), rows(action.rotation)
        if not all_finite(*wanted, *rotation[0], *rotation[1], *rotation[2], action.width):
            return Command.hold(action.time, "non-finite target from the policy")
        target = tuple(min(hi, max(lo, v)) for v, lo, hi in zip(wanted, self._lo, self._hi, strict=True))
        clipped = target != wanted
        low, high = self.config.gripper_range
        width = min(high, max(low, float(action.width)))
        gripper_changed = True
        if previous is not None:
            assert previous.position is not None and previous.rotation is not None  # a move or a Pose has both
            here, facing = vec3(previous.position.tolist()), rows(previous.rotation.tolist())
            step = tuple(t - h for t, h in zip(target, here, strict=True))
            distance = norm(step)
            if distance > max_step_m:
                scale = max_step_m / distance
                target = tuple(h + d * scale for h, d in zip(here, step, strict=True))
                clipped = True
            angle = rotation_angle(facing, rotation)
            if angle > max_step_rad:
                rotation = slerp(facing, rotation, max_step_rad / angle)
                clipped = True
            if previous.width is not None and abs(width - previous.width) <= self.config.gripper_threshold_m:
                width, gripper_changed = previous.width, False
        return Command(
            kind="move",
            time=action.time,
            position=np.array(target),
            rotation=np.array(rotation),
            width=width,
            gripper_changed=gripper_changed,
            clipped=clipped,
        )
