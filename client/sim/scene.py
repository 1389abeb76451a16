"""The tabletop: table, floor, coloured blocks, and a two-finger gripper drawn at the TCP pose.

Base frame: x forward, y left, z up, the table top at z = 0. The TCP is the point between
the fingertips; its z axis points from the palm towards the fingertips (down at the
official ready pose, 180 degrees about y) and the fingers close along its y axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...protocol.options import option
from .geometry import Box, Colour, rot_z

TABLE_COLOUR: Colour = (0.72, 0.62, 0.48)
FLOOR_COLOUR: Colour = (0.32, 0.32, 0.35)
WALL_COLOUR: Colour = (0.62, 0.64, 0.66)
BLOCK_COLOURS: dict[str, Colour] = {"red": (0.85, 0.12, 0.10), "green": (0.12, 0.62, 0.22), "blue": (0.14, 0.28, 0.82)}
FINGER_COLOUR: Colour = (0.22, 0.22, 0.24)
PALM_COLOUR: Colour = (0.55, 0.56, 0.58)
READY_POSITION = (0.5, 0.0, 0.17)  # the official ready pose (eval_agent.py)
READY_ROTATION = np.diag([-1.0, 1.0, -1.0])  # 180 degrees about y: the tool points down


@dataclass(frozen=True)
class GripperGeometry:
    finger_length: float = option("finger length along the approach axis, metres", 0.05)
    finger_width: float = option("finger extent along the TCP x axis, metres", 0.02)
    finger_thickness: float = option("finger extent along the closing axis, metres", 0.01)
    max_width: float = option("largest opening, metres (Dahuan AG-95 stroke)", 0.095)
    speed: float = option("finger closing speed, metres of opening per second", 0.2)

    def boxes(self, position: np.ndarray, rotation: np.ndarray, opening: float) -> list[Box]:
        """Fingers, palm and wrist for a TCP pose and the current opening between the fingers."""
        length, t = self.finger_length, self.finger_thickness
        parts = [
            ((0.0, +(opening / 2 + t / 2), -length / 2), (self.finger_width / 2, t / 2, length / 2), FINGER_COLOUR),
            ((0.0, -(opening / 2 + t / 2), -length / 2), (self.finger_width / 2, t / 2, length / 2), FINGER_COLOUR),
            ((0.0, 0.0, -length - 0.012), (0.022, self.max_width / 2 + t, 0.012), PALM_COLOUR),
            ((0.0, 0.0, -length - 0.024 - 0.05), (0.03, 0.03, 0.05), PALM_COLOUR),
        ]
        names = ("finger_left", "finger_right", "palm", "wrist")
        return [
            Box(position + rotation @ np.array(c), rotation, np.array(h), colour, name)
            for (c, h, colour), name in zip(parts, names, strict=True)
        ]


@dataclass(frozen=True)
class TaskConfig:
    """Pick up the red block: where blocks appear and what counts as a grasp and a lift."""

    block_size: float = option("cube edge, metres", 0.04)
    target_x: tuple[float, float] = option("red block centre x range (base frame), metres", (0.42, 0.58))
    target_y: tuple[float, float] = option("red block centre y range, metres", (-0.14, 0.14))
    yaw_deg: float = option("block yaw drawn from [-yaw_deg, yaw_deg]", 30.0)
    distractors: int = option("other blocks on the table (green, blue)", 2)
    distractor_x: tuple[float, float] = option("distractor x range, metres", (0.32, 0.68))
    distractor_y: tuple[float, float] = option("distractor y range, metres", (-0.24, 0.24))
    min_separation: float = option("smallest distance between block centres, metres", 0.1)
    grasp_lateral_m: float = option("block centre offset tolerated along the closing axis, metres", 0.02)
    grasp_side_m: float = option("block centre offset tolerated along the finger width, metres", 0.015)
    grasp_overlap_m: float = option("fingers must overlap the block this much vertically, metres", 0.015)
    grasp_yaw_deg: float = option("largest misalignment between the fingers and the block faces", 15.0)
    grasp_tilt_deg: float = option("largest tilt of the tool away from pointing down", 20.0)
    lift_m: float = option("success: the held block is this far above its resting height", 0.05)
    episode_s: float = option("an episode fails after this many seconds", 15.0)
    start_jitter_m: float = option("random offset of the start pose around the ready pose, per axis", 0.02)

    def __post_init__(self) -> None:
        if self.block_size <= 0 or self.lift_m <= 0 or self.episode_s <= 0:
            raise ValueError("block_size, lift_m and episode_s must be positive")
        if self.distractors > len(BLOCK_COLOURS) - 1:
            raise ValueError(f"at most {len(BLOCK_COLOURS) - 1} distractors (one per spare colour)")


@dataclass
class Block:
    """A block's pose; mutable because the gripper carries it."""

    colour: str
    position: np.ndarray
    rotation: np.ndarray

    def box(self, size: float) -> Box:
        return Box(
            self.position.copy(), self.rotation.copy(), np.full(3, size / 2), BLOCK_COLOURS[self.colour], self.colour
        )


def hides(viewpoint: np.ndarray, target: np.ndarray, other: np.ndarray, size: float) -> bool:
    """Whether a block at `other` stands between `viewpoint` and the block at `target` (top view)."""
    ray = target[:2] - viewpoint[:2]
    along = float(np.dot(other[:2] - viewpoint[:2], ray) / np.dot(ray, ray))
    if not 0.0 < along < 1.0:
        return False
    closest = viewpoint[:2] + along * ray
    return float(np.linalg.norm(other[:2] - closest)) < 1.5 * size


def sample_blocks(task: TaskConfig, rng: np.random.Generator, viewpoint: np.ndarray | None = None) -> list[Block]:
    """The red block first, then distractors, never closer than `min_separation` and never hiding
    the red block from `viewpoint` (the camera) when one is given (rejection sampling)."""
    resting_z = task.block_size / 2

    def draw(xr: tuple[float, float], yr: tuple[float, float]) -> np.ndarray:
        return np.array([rng.uniform(*xr), rng.uniform(*yr), resting_z])

    def yaw() -> np.ndarray:
        return rot_z(np.deg2rad(rng.uniform(-task.yaw_deg, task.yaw_deg)))

    blocks = [Block("red", draw(task.target_x, task.target_y), yaw())]
    for colour in [c for c in BLOCK_COLOURS if c != "red"][: task.distractors]:
        for _ in range(1000):
            position = draw(task.distractor_x, task.distractor_y)
            apart = all(np.linalg.norm(position[:2] - b.position[:2]) >= task.min_separation for b in blocks)
            hidden = viewpoint is not None and hides(viewpoint, blocks[0].position, position, task.block_size)
            if apart and not hidden:
                blocks.append(Block(colour, position, yaw()))
                break
        else:
            raise RuntimeError("could not place the distractor blocks: widen distractor_x/y or lower min_separation")
    return blocks


def static_boxes() -> list[Box]:
    """Table (top at z = 0), floor, and a wall 2 m behind the robot: over 3 m from the camera, the
    depth the official preprocessing truncates, as a room's far wall usually is."""
    return [
        Box(np.array([0.5, 0.0, -0.025]), np.eye(3), np.array([0.55, 0.7, 0.025]), TABLE_COLOUR, "table"),
        Box(np.array([0.5, 0.0, -0.8]), np.eye(3), np.array([4.0, 4.0, 0.05]), FLOOR_COLOUR, "floor"),
        Box(np.array([-2.0, 0.0, 0.5]), np.eye(3), np.array([0.05, 4.0, 1.5]), WALL_COLOUR, "wall"),
    ]
