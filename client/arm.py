"""Arms the client can drive: the protocol, a simulated arm, and a Flexiv-style adapter."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol

import numpy as np

from .actions import Command
from .tick_math import all_finite, norm, rotation_angle, rows, slerp, vec3


class Arm(Protocol):
    """Receives base-frame move commands; `current_pose` may return None if unknown."""

    def send(self, command: Command) -> None: ...

    def current_pose(self) -> tuple[np.ndarray, np.ndarray] | None: ...


class SimulatedArm:
    """Moves toward each commanded pose at bounded speed and records every command.

    Time comes from the commands themselves, so the simulation runs at whatever rate the
    control loop does.
    """

    def __init__(
        self, position=(0.5, 0.0, 0.17), rotation=None, max_speed_m_s: float = 0.5, max_rot_speed_rad_s: float = 2.0
    ):
        # the state in plain floats: send() runs on the control thread (tick_math.py says why)
        self._position = vec3(np.asarray(position, dtype=np.float64).tolist())
        # the official ready pose: 180 degrees about y
        ready = np.diag([-1.0, 1.0, -1.0]) if rotation is None else np.asarray(rotation, dtype=np.float64)
        self._rotation = rows(ready.tolist())
        self.width = 0.0
        self.max_speed, self.max_rot_speed = max_speed_m_s, max_rot_speed_rad_s
        self.commands: list[Command] = []
        self.gripper_commands: list[float] = []
        self._last_time: float | None = None
        self._lock = threading.Lock()

    @property
    def position(self) -> np.ndarray:
        return np.array(self._position)

    @position.setter
    def position(self, value: np.ndarray) -> None:  # e.g. a test moving the arm by hand
        with self._lock:
            self._position = vec3(np.asarray(value, dtype=np.float64).tolist())

    @property
    def rotation(self) -> np.ndarray:
        return np.array(self._rotation)

    @rotation.setter
    def rotation(self, value: np.ndarray) -> None:
        with self._lock:
            self._rotation = rows(np.asarray(value, dtype=np.float64).tolist())

    def send(self, command: Command) -> None:
        if not command.is_move:
            raise ValueError("the arm only receives move commands; a hold sends nothing")
        # a move has all three
        assert command.position is not None and command.rotation is not None and command.width is not None
        target, facing = vec3(command.position.tolist()), rows(command.rotation.tolist())
        if not all_finite(*target, *facing[0], *facing[1], *facing[2]):
            raise ValueError("refusing a non-finite pose")
        with self._lock:
            elapsed = 0.0 if self._last_time is None else max(0.0, command.time - self._last_time)
            self._last_time = command.time
            step = tuple(t - h for t, h in zip(target, self._position, strict=True))
            distance = norm(step)
            reach = self.max_speed * elapsed
            if distance <= reach:
                self._position = target
            else:
                self._position = vec3([h + d * (reach / distance) for h, d in zip(self._position, step, strict=True)])
            angle = rotation_angle(self._rotation, facing)
            turn = self.max_rot_speed * elapsed
            self._rotation = facing if angle <= turn else slerp(self._rotation, facing, turn / angle)
            if command.gripper_changed:
                self.width = float(command.width)
                self.gripper_commands.append(self.width)
            self.commands.append(command)

    def current_pose(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return np.array(self._position), np.array(self._rotation)


class FlexivArm:
    """Emits the official robot's formats: a TCP pose [x, y, z, qw, qx, qy, qz] and a gripper width.

    Connect your driver: e.g. `FlexivArm(robot.send_tcp_pose, gripper.set_width)`.
    """

    def __init__(
        self,
        send_tcp_pose: Callable[[list[float]], None],
        send_gripper_width: Callable[[float], None],
        read_tcp_pose: Callable[[], list[float]] | None = None,
    ):
        self._send_pose, self._send_width, self._read_pose = send_tcp_pose, send_gripper_width, read_tcp_pose

    def send(self, command: Command) -> None:
        self._send_pose(command.flexiv_pose())
        if command.gripper_changed:
            assert command.width is not None  # flexiv_pose() refused a hold
            self._send_width(float(command.width))

    def current_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self._read_pose is None:
            return None
        from ..protocol.calibration import tcp_pose_matrix

        matrix = tcp_pose_matrix(np.asarray(self._read_pose(), dtype=np.float64))
        return matrix[:3, 3], matrix[:3, :3]
