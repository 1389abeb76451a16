"""A virtual RealSense: renders aligned colour + 16-bit depth of boxes by ray casting.

Depth carries what real D4xx frames show (compare ../shared/data/rgbd): noise that grows
with the square of the distance, millimetre quantisation, short runs of missing pixels
left of near surfaces (stereo occlusion) and a few isolated dropouts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ...protocol.frames import RGBD, Intrinsics
from ...protocol.options import option
from .geometry import Box
from .raycast import ray_box


@dataclass(frozen=True)
class CameraModel:
    """One colour camera with depth registered to it."""

    serial: str
    width: int
    height: int
    intrinsics: Intrinsics
    depth_scale: float = 0.001  # metres per depth unit (D4xx: millimetres)


CAMERA_MODELS: dict[str, CameraModel] = {
    # The official global camera (RISE eval_agent.py intrinsics, serial 750612070851).
    "d415-1280x720": CameraModel(
        "750612070851", 1280, 720, Intrinsics(922.37457275, 922.46069336, 637.55419922, 368.37557983)
    ),
    # A D435 colour stream at 640x480 (typical factory intrinsics); a quarter of the pixels.
    "d435-640x480": CameraModel("sim640x480", 640, 480, Intrinsics(615.37, 615.55, 318.91, 241.62)),
}


@dataclass(frozen=True)
class DepthNoise:
    sigma_at_1m: float = option("depth noise standard deviation at 1 m (grows with distance squared), metres", 0.0012)
    edge_jump_m: float = option("a neighbour this much nearer makes an occlusion edge", 0.015)
    edge_hole_mean_px: float = option("mean length of the missing run beside an edge, pixels", 3.0)
    edge_hole_max_px: int = option("longest missing run beside an edge, pixels", 16)
    dropout_rate: float = option("fraction of pixels that drop out on their own", 0.0015)
    min_depth_m: float = option("nearer than this the sensor returns nothing", 0.2)
    colour_sigma: float = option("colour noise standard deviation, 8-bit units", 2.0)

    def __post_init__(self) -> None:
        if self.sigma_at_1m < 0 or self.dropout_rate < 0 or self.edge_hole_mean_px < 1 or self.edge_hole_max_px < 1:
            raise ValueError("depth noise parameters must be non-negative (hole lengths at least 1 pixel)")


NO_NOISE = DepthNoise(
    sigma_at_1m=0.0, edge_hole_mean_px=1.0, edge_hole_max_px=1, dropout_rate=0.0, colour_sigma=0.0, edge_jump_m=np.inf
)
LIGHT = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])  # base frame, towards the light


class VirtualCamera:
    """Renders `RGBD` frames of a list of boxes from a fixed pose (base_from_camera, optical frame)."""

    def __init__(self, model: CameraModel, base_from_camera: np.ndarray, noise: DepthNoise = DepthNoise()):
        self.model, self.noise = model, noise
        self.base_from_camera = np.asarray(base_from_camera, dtype=np.float64)
        k = model.intrinsics
        v, u = np.mgrid[0 : model.height, 0 : model.width]
        # Rays through integer pixel coordinates, as open3d back-projects them; unit z = z-depth.
        rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=np.float64)], axis=-1)
        self._rays_camera = rays.reshape(-1, 3)
        self._rays_base = self._rays_camera @ self.base_from_camera[:3, :3].T
        self._origin = self.base_from_camera[:3, 3]
        self._static: tuple[tuple[int, ...], np.ndarray, np.ndarray] | None = None

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Base-frame points [N, 3] -> pixel coordinates [N, 2] (u, v) and depth [N]."""
        camera_from_base = np.linalg.inv(self.base_from_camera)
        p = np.asarray(points) @ camera_from_base[:3, :3].T + camera_from_base[:3, 3]
        k = self.model.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([k.fx * p[:, 0] / p[:, 2] + k.cx, k.fy * p[:, 1] / p[:, 2] + k.cy], axis=-1)
        return uv, p[:, 2]

    def _candidate_pixels(self, box: Box) -> np.ndarray:
        """Flat indices of the pixels a box can cover: its projected bounding rectangle."""
        m = self.model
        uv, depth = self.project(box.corners())
        if np.any(depth <= 1e-6):
            return np.arange(m.width * m.height)  # partly behind the camera: test every ray
        u0, v0 = np.floor(uv.min(0)).astype(int)
        u1, v1 = np.ceil(uv.max(0)).astype(int)
        u0, u1 = max(u0, 0), min(u1, m.width - 1)
        v0, v1 = max(v0, 0), min(v1, m.height - 1)
        if u0 > u1 or v0 > v1:
            return np.zeros(0, dtype=np.int64)
        rows, cols = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
        return (rows * m.width + cols).reshape(-1)

    def render_clean(self, boxes: list[Box], static: Sequence[Box] = ()) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free z-depth [H, W] float32 (inf = nothing hit) and colour [H, W, 3] float32 in [0, 255].

        `static` boxes (table, floor) are rendered once and reused: they cover every pixel
        and would otherwise dominate the cost of each frame.
        """
        key = tuple(id(b) for b in static)
        if self._static is None or self._static[0] != key:
            empty = np.full(self._rays_base.shape[0], np.inf, dtype=np.float32)
            self._static = (key, *self._cast(static, empty, np.zeros((len(empty), 3), dtype=np.float32)))
        _, depth, colour = self._static
        depth, colour = self._cast(boxes, depth.copy(), colour.copy())
        m = self.model
        return depth.reshape(m.height, m.width), colour.reshape(m.height, m.width, 3)

    def _cast(self, boxes: Sequence[Box], depth: np.ndarray, colour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Z-buffer `boxes` into flat depth [H*W] and colour [H*W, 3] buffers."""
        for box in boxes:
            index = self._candidate_pixels(box)
            if len(index) == 0:
                continue
            t, normal = ray_box(self._origin, self._rays_base[index], box)
            nearer = t < depth[index]
            if not nearer.any():
                continue
            index, t, normal = index[nearer], t[nearer], normal[nearer]
            depth[index] = t
            shade = 0.45 + 0.55 * np.clip(normal @ LIGHT, 0.0, 1.0)
            colour[index] = np.asarray(box.colour) * shade[:, None] * 255
        return depth, colour

    def render(
        self, boxes: list[Box], rng: np.random.Generator, capture_time: float = 0.0, static: Sequence[Box] = ()
    ) -> RGBD:
        """A noisy frame: uint8 colour and uint16 depth registered to it (0 = no measurement)."""
        depth, colour = self.render_clean(boxes, static)
        n = self.noise
        depth_noise, dropout, colour_noise = _noise_fields(depth.shape, rng)
        with np.errstate(invalid="ignore", over="ignore"):
            noisy = depth + depth_noise * np.float32(n.sigma_at_1m) * depth * depth  # inf stays inf
            missing = ~(depth >= n.min_depth_m) | ~np.isfinite(noisy) | (dropout < n.dropout_rate)
        missing |= _edge_holes(depth, n, rng)
        units = np.rint(noisy * np.float32(1.0 / self.model.depth_scale))
        units[missing] = 0
        depth_image = np.clip(units, 0, 65535).astype(np.uint16)
        rgb = colour + colour_noise * np.float32(n.colour_sigma)
        colour_image = np.rint(np.clip(rgb, 0, 255, out=rgb), out=rgb).astype(np.uint8)
        return RGBD(colour_image, depth_image, self.model.intrinsics, self.model.depth_scale, capture_time)


_BANK_MARGIN = 64


@lru_cache(maxsize=4)
def _noise_bank(height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian depth noise, uniform dropout draws and gaussian colour noise, a margin larger than a frame."""
    rng = np.random.default_rng(20261216)
    shape = (height + _BANK_MARGIN, width + _BANK_MARGIN)
    bank = (
        rng.standard_normal(shape, dtype=np.float32),
        rng.random(shape, dtype=np.float32),
        rng.standard_normal((*shape, 3), dtype=np.float32),
    )
    for array in bank:
        array.flags.writeable = False
    return bank


def _noise_fields(shape: tuple[int, int], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """This frame's depth noise, dropout draws and colour noise: random windows of a fixed bank, the
    gaussian ones with a random sign. Drawing 1.2 M fresh normals per frame would cost more than the
    ray casting, and a control loop renders ten frames a second."""
    height, width = shape

    def window(array: np.ndarray) -> np.ndarray:
        dy, dx = rng.integers(0, _BANK_MARGIN, 2)
        return array[dy : dy + height, dx : dx + width]

    depth_noise, dropout, colour_noise = _noise_bank(height, width)
    sign = np.float32(1.0 if rng.random() < 0.5 else -1.0)
    return window(depth_noise) * sign, window(dropout), window(colour_noise) * sign


def _edge_holes(depth: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Runs of missing pixels left of near surfaces: a D4xx matches against its left imager, which
    sees background there that the right imager cannot (the "invalid depth band")."""
    holes = np.zeros(depth.shape, dtype=bool)
    finite = np.minimum(depth, np.float32(1e3))
    nearer_right = finite[:, :-1] - finite[:, 1:] > noise.edge_jump_m
    rows, cols = np.nonzero(nearer_right)  # pixel (r, c) is background, (r, c + 1) the near edge
    if len(rows) == 0:
        return holes
    length = np.minimum(rng.geometric(1.0 / noise.edge_hole_mean_px, len(rows)), noise.edge_hole_max_px)
    for k in range(int(length.max())):
        active = (k < length) & (cols - k >= 0)
        holes[rows[active], cols[active] - k] = True
    return holes
