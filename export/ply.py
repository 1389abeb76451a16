"""A coloured point cloud as a binary little-endian PLY (reads in open3d, MeshLab, CloudCompare)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .view_scene import ViewScene

__all__ = ["scene_points", "write_ply"]

TRAJECTORY_SAMPLES = 12  # points per action step, so the path shows as a line in a point viewer
_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """xyz float [N, 3] metres, rgb uint8 [N, 3]."""
    if xyz.shape != rgb.shape or xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(
            f"write_ply needs xyz [N, 3] and uint8 rgb [N, 3], got {xyz.shape} and {rgb.dtype} {rgb.shape}"
        )
    vertices = np.empty(len(xyz), dtype=_VERTEX)
    for k, name in enumerate("xyz"):
        vertices[name] = xyz[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertices[name] = rgb[:, k]
    properties = "".join(f"property {'float' if name in 'xyz' else 'uchar'} {name}\n" for name in _VERTEX.names or ())
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n{properties}end_header\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as out:
        out.write(header.encode("ascii"))
        out.write(vertices.tobytes())


def scene_points(scene: ViewScene) -> tuple[np.ndarray, np.ndarray]:
    """The encoder's input in true colours plus the trajectory as a dense magenta-to-yellow path."""
    positions = scene.actions[:, :3].astype(np.float64)
    if len(positions) < 2:  # no chunk (an empty crop) or one action: nothing to interpolate
        path, f = positions, np.zeros((len(positions), 1))
    else:
        t = np.linspace(0.0, len(positions) - 1, (len(positions) - 1) * TRAJECTORY_SAMPLES + 1)
        path = np.stack([np.interp(t, np.arange(len(positions)), positions[:, k]) for k in range(3)], axis=1)
        f = (t / t[-1])[:, None]
    colours = np.rint((1 - f) * np.array([230, 0, 230]) + f * np.array([255, 220, 0])).astype(np.uint8)
    xyz = np.concatenate([scene.cloud_xyz.astype(np.float64), path])
    return xyz, np.concatenate([scene.cloud_rgb, colours])
