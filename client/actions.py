"""Timed action values on the robot side (base frame, robot monotonic clock)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rotation import matrix_to_quaternion, orthonormalize, quaternion_slerp, quaternion_to_matrix


def average_rotations(rotations: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean of rotation matrices, projected back onto SO(3) (not a rot6d average)."""
    mean = np.tensordot(weights, rotations, axes=1)
    return orthonormalize(mean)


@dataclass(frozen=True)
class Prediction:
    """One chunk's proposal for one instant."""

    position: np.ndarray  # [3] metres, base frame
    rotation: np.ndarray  # [3, 3]
    width: float  # metres
    age_steps: float  # (t - capture time) / dt: how many action steps old the chunk's frame is
    capture_time: float
    arrival_time: float
    end_time: float  # when the chunk's last action is due


@dataclass(frozen=True)
class TimedChunk:
    """A chunk in the base frame; element i is due at times[i] (robot monotonic seconds)."""

    request_id: str
    capture_time: float
    arrival_time: float
    dt: float
    times: np.ndarray  # [T]
    positions: np.ndarray  # [T, 3]
    rotations: np.ndarray  # [T, 3, 3]
    widths: np.ndarray  # [T]
    quaternions: np.ndarray  # [T, 4], the rotations again, for cheap interpolation

    @property
    def end_time(self) -> float:
        return float(self.times[-1])

    def __len__(self) -> int:
        return len(self.times)

    def after(self, t: float) -> TimedChunk | None:
        """The actions due at or after t (None if none are): late actions are dropped, not executed."""
        keep = self.times >= t
        if not keep.any():
            return None
        if keep.all():
            return self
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
        )

    def sample(self, t: float) -> Prediction | None:
        """Linear interpolation between the two actions around t; None outside the chunk."""
        if t < self.times[0] or t > self.times[-1]:
            return None
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        if i >= len(self.times) - 1:
            position, rotation, width = self.positions[-1], self.rotations[-1], float(self.widths[-1])
        else:
            frac = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
            position = (1 - frac) * self.positions[i] + frac * self.positions[i + 1]
            width = float((1 - frac) * self.widths[i] + frac * self.widths[i + 1])
            if frac == 0.0:
                rotation = self.rotations[i]
            else:
                q = quaternion_slerp(self.quaternions[i], self.quaternions[i + 1], frac)
                rotation = quaternion_to_matrix(q)
        return Prediction(
            position=position,
            rotation=rotation,
            width=width,
            age_steps=(t - self.capture_time) / self.dt,
            capture_time=self.capture_time,
            arrival_time=self.arrival_time,
            end_time=self.end_time,
        )


@dataclass(frozen=True)
class TimedAction:
    """The ensembled target for one instant."""

    time: float
    position: np.ndarray
    rotation: np.ndarray
    width: float
    num_predictions: int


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
