"""The kinematic tabletop world: blocks, a gripper that can hold one, a camera, and the arm that moves it.

No physics engine: a block is grasped when the closing fingers reach it while it sits
between them (position, height, alignment within `TaskConfig` tolerances); a held block
moves rigidly with the TCP and drops back onto the table when the fingers open.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ...protocol.frames import RGBD
from ...protocol.options import option, section
from ...protocol.rotation import pose_to_matrix
from ..arm import SimulatedArm
from .camera import CAMERA_MODELS, DepthNoise, VirtualCamera
from .geometry import Box, look_at, rot_z, wrap_quarter_turn, yaw_of
from .scene import READY_POSITION, READY_ROTATION, Block, GripperGeometry, TaskConfig, sample_blocks, static_boxes


@dataclass(frozen=True)
class SimConfig:
    camera: str = option(f"virtual camera, one of {sorted(CAMERA_MODELS)}", "d435-640x480")
    # A level side view: the table top is then one camera-frame plane (y = 0.16 m), which the
    # demo model's workspace crop leaves out, as cropping to the scene is meant to.
    camera_eye: tuple[float, float, float] = option("camera position (base frame), metres", (1.25, 0.0, 0.16))
    camera_target: tuple[float, float, float] = option("point the camera looks at (base frame)", (0.5, 0.0, 0.16))
    open_width: float = option("gripper opening when open, metres", 0.08)
    arm_speed: float = option("arm translation speed limit, metres per second", 0.5)
    noise: DepthNoise = section("the virtual camera's depth noise and holes", DepthNoise, group="depth noise")
    task: TaskConfig = section("block placement, grasp tolerances, success", TaskConfig, group="task")
    gripper: GripperGeometry = section("the two-finger gripper", GripperGeometry, group="gripper")

    def __post_init__(self) -> None:
        if self.camera not in CAMERA_MODELS:
            raise ValueError(f"unknown camera {self.camera!r}; choose one of {sorted(CAMERA_MODELS)}")
        if not self.task.block_size < self.open_width <= self.gripper.max_width:
            raise ValueError("open_width must exceed the block size and fit the gripper's stroke")

    @property
    def base_from_camera(self) -> np.ndarray:
        return look_at(np.array(self.camera_eye), np.array(self.camera_target))


class SimArm(SimulatedArm):
    """SimulatedArm that carries the world along: a held block follows every move."""

    def __init__(self, world: Tabletop, **kwargs):
        super().__init__(**kwargs)
        self._world = world

    def send(self, command) -> None:
        super().send(command)
        self._world.arm_moved()


class Tabletop:
    """One episode's world, seeded: block layout, start pose and sensor noise all follow `seed`."""

    def __init__(self, config: SimConfig, seed: int):
        self.config, self.seed = config, seed
        task = config.task
        layout_rng = np.random.default_rng([seed, 0])
        self.blocks: list[Block] = sample_blocks(task, layout_rng, viewpoint=np.asarray(config.camera_eye))
        start = np.asarray(READY_POSITION) + layout_rng.uniform(-1, 1, 3) * task.start_jitter_m
        self.arm = SimArm(self, position=start, rotation=READY_ROTATION.copy(), max_speed_m_s=config.arm_speed)
        self.arm.width = config.open_width
        self.opening = config.open_width
        self.held: Block | None = None
        self._held_offset = np.eye(4)
        self.time: float | None = None
        self.camera = VirtualCamera(CAMERA_MODELS[config.camera], config.base_from_camera, config.noise)
        self._noise_rng = np.random.default_rng([seed, 1])
        self._static = static_boxes()
        self._lock = threading.Lock()

    # ------------------------------------------------------------ observation
    @property
    def target(self) -> Block:
        return self.blocks[0]

    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arm.current_pose()

    def boxes(self) -> list[Box]:
        """What moves: the blocks and the gripper (the table and floor are `static_boxes()`)."""
        position, rotation = self.tcp()
        with self._lock:
            blocks = [b.box(self.config.task.block_size) for b in self.blocks]
            opening = self.opening
        return [*blocks, *self.config.gripper.boxes(position, rotation, opening)]

    def render(self, capture_time: float = 0.0) -> RGBD:
        return self.camera.render(self.boxes(), self._noise_rng, capture_time, static=self._static)

    @property
    def lifted(self) -> float:
        """How far the red block is above its resting height (0 unless held)."""
        return float(self.target.position[2] - self.config.task.block_size / 2)

    @property
    def success(self) -> bool:
        return self.held is self.target and self.lifted >= self.config.task.lift_m

    # ------------------------------------------------------------ dynamics
    def advance(self, t: float) -> None:
        """Move the fingers towards the commanded width up to time t; grasp or release on the way."""
        task, gripper = self.config.task, self.config.gripper
        with self._lock:
            dt = 0.0 if self.time is None else max(0.0, t - self.time)
            self.time = t
            commanded = float(np.clip(self.arm.width, 0.0, gripper.max_width))
            if self.held is not None:
                if commanded <= task.block_size + 0.01:
                    return  # the fingers stay on the block
                self._release()
            step = gripper.speed * dt
            closing_to = max(commanded, self.opening - step)
            opened = min(commanded, self.opening + step) if commanded > self.opening else closing_to
            if opened < task.block_size <= self.opening:
                block = self._graspable()
                if block is not None:
                    self._grasp(block)
                    return
            self.opening = opened

    def arm_moved(self) -> None:
        with self._lock:
            if self.held is None:
                return
            position, rotation = self.arm.current_pose()
            pose = pose_to_matrix(position, rotation) @ self._held_offset
            self.held.position, self.held.rotation = pose[:3, 3].copy(), pose[:3, :3].copy()

    def _graspable(self) -> Block | None:
        task, length = self.config.task, self.config.gripper.finger_length
        position, rotation = self.arm.current_pose()
        tilt = np.degrees(np.arccos(np.clip(-rotation[2, 2], -1.0, 1.0)))
        if tilt > task.grasp_tilt_deg:
            return None
        closing_axis_yaw = float(np.arctan2(rotation[1, 1], rotation[0, 1]))
        half = task.block_size / 2
        for block in self.blocks:
            local = rotation.T @ (block.position - position)
            overlap = min(0.0, local[2] + half) - max(-length, local[2] - half)
            misalignment = abs(np.degrees(wrap_quarter_turn(closing_axis_yaw - yaw_of(block.rotation))))
            if (
                abs(local[1]) <= task.grasp_lateral_m
                and abs(local[0]) <= task.grasp_side_m
                and overlap >= task.grasp_overlap_m
                and misalignment <= task.grasp_yaw_deg
            ):
                return block
        return None

    def _grasp(self, block: Block) -> None:
        position, rotation = self.arm.current_pose()
        self.held = block
        self.opening = self.config.task.block_size
        self._held_offset = np.linalg.inv(pose_to_matrix(position, rotation)) @ pose_to_matrix(
            block.position, block.rotation
        )

    def _release(self) -> None:
        block = self.held
        assert block is not None
        block.position = np.array([block.position[0], block.position[1], self.config.task.block_size / 2])
        block.rotation = rot_z(yaw_of(block.rotation))
        self.held = None
