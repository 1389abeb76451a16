"""Timed action values on the robot side (base frame, robot monotonic clock)."""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..protocol.rotation import matrix_to_quaternion
from .tick_math import Quaternion, Rows, Vec3, lerp, quaternion_slerp, quaternion_to_rows, rows, vec3


class Prediction(NamedTuple):
    """One chunk's proposal for one instant.

    Made on the control thread every tick, so plain floats in a tuple: a frozen dataclass's
    __init__ costs several times as much (tick_math.py says why that matters).
    """

    position: Vec3  # metres, base frame
    rotation: Rows  # 3x3, row by row
    width: float  # metres
    age_steps: float  # (t - capture time) / dt: how many action steps old the chunk's frame is
    capture_time: float
    arrival_time: float
    end_time: float  # when the chunk's last action is due


@dataclass(frozen=True)
class TimedChunk:
    """A chunk in the base frame; element i is due at times[i] (robot monotonic seconds).

    It proposes targets for valid_from <= t <= usable_until: nothing before valid_from (the
    reply's arrival, once late actions are cut), nothing after its last action or its age limit.
    """

    request_id: str
    capture_time: float
    arrival_time: float
    dt: float
    times: np.ndarray  # [T]
    positions: np.ndarray  # [T, 3]
    rotations: np.ndarray  # [T, 3, 3]
    widths: np.ndarray  # [T]
    quaternions: np.ndarray  # [T, 4], the rotations again, for cheap interpolation
    expires_at: float = float("inf")  # capture_time + the action-age limit
    valid_from: float = float("-inf")
    # the arrays again as floats, made once on arrival, so that sample() on the control thread
    # needs no numpy call
    _times: list[float] = field(init=False, repr=False, compare=False)
    _positions: list[Vec3] = field(init=False, repr=False, compare=False)
    _rotations: list[Rows] = field(init=False, repr=False, compare=False)
    _quaternions: list[Quaternion] = field(init=False, repr=False, compare=False)
    _widths: list[float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_times", [float(t) for t in self.times.tolist()])
        object.__setattr__(self, "_positions", [vec3(p) for p in self.positions.tolist()])
        object.__setattr__(self, "_rotations", [rows(r) for r in self.rotations.tolist()])
        object.__setattr__(self, "_quaternions", [tuple(map(float, q)) for q in self.quaternions.tolist()])
        object.__setattr__(self, "_widths", [float(w) for w in self.widths.tolist()])

    @property
    def end_time(self) -> float:
        return self._times[-1]

    @property
    def usable_until(self) -> float:
        return min(self.end_time, self.expires_at)

    def __len__(self) -> int:
        return len(self.times)

    def due_from(self, t: float) -> int:
        """How many actions are due at or after t."""
        return int(len(self.times) - np.searchsorted(self.times, t, side="left"))

    def after(self, t: float) -> TimedChunk | None:
        """Only what is still ahead of t (None if nothing is): late actions are never executed.

        The last action before t stays as an interpolation anchor, so a tick just after t that
        falls before the next action still gets a target.
        """
        first = int(np.searchsorted(self.times, t, side="left"))
        if first == len(self.times):
            return None
        keep = slice(max(first - 1, 0), None)
        return TimedChunk(
            self.request_id,
            self.capture_time,
            self.arrival_time,
            self.dt,
            self.times[keep],
            self.positions[keep],
            self.rotations[keep],
            self.widths[keep],
            self.quaternions[keep],
            self.expires_at,
            max(self.valid_from, t),
        )

    def sample(self, t: float) -> Prediction | None:
        """Linear interpolation between the two actions around t; None outside the usable span."""
        times = self._times
        if t < times[0] or t < self.valid_from or t > times[-1] or t > self.expires_at:
            return None
        i = bisect.bisect_right(times, t) - 1
        if i >= len(times) - 1:
            position, rotation, width = self._positions[-1], self._rotations[-1], self._widths[-1]
        else:
            frac = (t - times[i]) / (times[i + 1] - times[i])
            position = lerp(self._positions[i], self._positions[i + 1], frac)  # type: ignore[assignment]
            width = (1 - frac) * self._widths[i] + frac * self._widths[i + 1]
            if frac == 0.0:
                rotation = self._rotations[i]
            else:
                q = quaternion_slerp(self._quaternions[i], self._quaternions[i + 1], frac)
                rotation = quaternion_to_rows(q)
        return Prediction(
            position=position,
            rotation=rotation,
            width=width,
            age_steps=(t - self.capture_time) / self.dt,
            capture_time=self.capture_time,
            arrival_time=self.arrival_time,
            end_time=times[-1],
        )


class TimedAction(NamedTuple):
    """The ensembled target for one instant (plain floats in a tuple, like Prediction)."""

    time: float
    position: Vec3
    rotation: Rows
    width: float
    num_predictions: int


@dataclass(frozen=True)
class Pose:
    """An end-effector pose in the base frame: where the per-tick motion limits are measured from."""

    position: np.ndarray  # [3] metres
    rotation: np.ndarray  # [3, 3]
    width: float | None = None  # gripper width, None if unknown (the next width is then commanded)

    def __post_init__(self) -> None:
        position = np.asarray(self.position, dtype=np.float64)
        rotation = np.asarray(self.rotation, dtype=np.float64)
        if position.shape != (3,) or rotation.shape != (3, 3):
            raise ValueError(f"a pose is a position [3] and a rotation [3, 3], got {position.shape}, {rotation.shape}")
        if not (np.isfinite(position).all() and np.isfinite(rotation).all()):
            raise ValueError("a pose must be finite")
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or np.linalg.det(rotation) < 0.999:
            raise ValueError("the pose's rotation is not a rotation matrix")
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "rotation", rotation)


@dataclass(frozen=True)
class Command:
    """What the client decided for one control tick. kind: 'move' or 'hold' (with a reason)."""

    kind: str
    time: float
    reason: str = ""
    position: np.ndarray | None = None  # [3] base frame, metres
    rotation: np.ndarray | None = None  # [3, 3]
    width: float | None = None  # gripper width to hold, metres
    gripper_changed: bool = False  # whether `width` is a new gripper command
    clipped: bool = False  # the safety filter changed the target

    @classmethod
    def hold(cls, time: float, reason: str) -> Command:
        return cls(kind="hold", time=time, reason=reason)

    @property
    def is_move(self) -> bool:
        return self.kind == "move"

    def flexiv_pose(self) -> list[float]:
        """[x, y, z, qw, qx, qy, qz], the official robot's (and tcp.npy's) pose format."""
        if not self.is_move:
            raise ValueError("a hold command has no pose")
        assert self.position is not None and self.rotation is not None  # a move has both
        return [*map(float, self.position), *map(float, matrix_to_quaternion(self.rotation))]
