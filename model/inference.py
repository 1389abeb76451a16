"""Inference values and the eager PyTorch pipeline (frames in, action chunks out, in batches).

`Pipeline` is the interface the server and `rise-infer` program against; the eager
pipeline here and the exported ONNX pipeline (`rise_serve.export.runtime`) implement it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from ..protocol.frames import RGBD
from .batching import collate
from .config import ProcessingConfig, RiseConfig
from .policy import RISE, EmptyCloudError
from .postprocess import unnormalize_actions
from .preprocess import DEFAULT_PREPROCESS, Cloud, Preprocessor, make_preprocessor


@dataclass(frozen=True)
class StageTimes:
    """Milliseconds spent per stage (for a batch: the whole batch's time)."""

    preprocess: float = 0.0
    encoder: float = 0.0
    transformer: float = 0.0
    diffusion: float = 0.0

    def total(self) -> float:
        return self.preprocess + self.encoder + self.transformer + self.diffusion


@dataclass(frozen=True)
class Chunk:
    """One frame's action chunk. actions: [T, 10] float32, camera frame (xyz m, rot6d, width m)."""

    actions: np.ndarray
    actions_normalized: np.ndarray
    num_tokens: int


@dataclass(frozen=True)
class BatchOutput:
    chunks: tuple[Chunk, ...]
    times: StageTimes = field(default_factory=StageTimes)


class Pipeline(Protocol):
    """What a serving engine needs from an inference backend."""

    config: RiseConfig
    processing: ProcessingConfig

    @property
    def exclusive_differs(self) -> bool:
        """True when an exclusive run is faster than a shared one (it busy-waits), so that the engine
        learns its time apart from the shared runs that admission plans the batches ahead with."""
        ...

    @property
    def setup_per_batch_size(self) -> bool:
        """True when the first run of each batch size pays a one-off setup (a CUDA graph capture,
        hundreds of ms), so that warm-up runs every size the engine may batch before serving."""
        ...

    def prepare(self, frame: RGBD | np.ndarray) -> Cloud: ...

    def run(self, clouds: Sequence[Cloud], noise: np.ndarray, exclusive: bool = False) -> BatchOutput:
        """exclusive: no other request waits while this batch runs, so it may keep the CPU's
        threads busy-waiting between operators (the result is the same either way)."""
        ...


def noise_from_seed(seed: int, horizon: int, action_dim: int) -> np.ndarray:
    """Initial diffusion noise [T, A] float32 from numpy's default generator (PCG64).

    The official code draws from torch's global RNG instead; to reproduce one of its runs
    bit for bit, pass that noise array explicitly.
    """
    return np.random.default_rng(seed).standard_normal((horizon, action_dim)).astype(np.float32)


def check_noise(noise: np.ndarray, batch: int, config: RiseConfig) -> np.ndarray:
    expected = (batch, config.num_action, config.action_dim)
    noise = np.asarray(noise)
    if noise.shape != expected or noise.dtype != np.float32:
        raise ValueError(f"initial noise must be float32 {expected}, got {noise.dtype} {noise.shape}")
    if not np.isfinite(noise).all():
        raise ValueError("initial noise contains NaN or infinite values")
    return noise


def prepare_checked(
    frame: RGBD | np.ndarray, processing: ProcessingConfig, preprocessor: Preprocessor | None = None
) -> Cloud:
    """Preprocess a frame (or a raw [N, 6] point array) and refuse an empty workspace crop."""
    preprocessor = preprocessor or make_preprocessor()
    cloud = (
        preprocessor.points(frame, processing)
        if isinstance(frame, np.ndarray)
        else preprocessor.frame(frame, processing)
    )
    if len(cloud) == 0:
        lo, hi = processing.workspace_min, processing.workspace_max
        raise EmptyCloudError(
            f"no points inside the workspace {lo}..{hi} m (camera frame): check the depth image, "
            "depth_scale and that the scene lies within the workspace"
        )
    return cloud


def batch_output(
    normalized: np.ndarray, num_tokens: torch.Tensor, processing: ProcessingConfig, stage_ms: dict[str, float]
) -> BatchOutput:
    """A batch's chunks from its normalised actions [B, T, A] and tokens per frame."""
    actions = unnormalize_actions(normalized, processing)
    counts = num_tokens.tolist()
    chunks = tuple(
        Chunk(actions=actions[i], actions_normalized=normalized[i], num_tokens=int(counts[i]))
        for i in range(len(normalized))
    )
    return BatchOutput(chunks=chunks, times=StageTimes(**stage_ms))


class Stopwatch:
    """Accumulates wall-clock milliseconds per named stage."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - start) * 1e3


class EagerPipeline:
    """The RISE model in eager PyTorch; the reference the exported pipeline is checked against."""

    exclusive_differs = False
    setup_per_batch_size = False

    def __init__(
        self,
        policy: RISE,
        processing: ProcessingConfig,
        device: str = "cpu",
        preprocess: str = DEFAULT_PREPROCESS,
        frame_threads: int = 1,
    ):
        self.policy = policy.eval().to(device)
        self.config = policy.config
        self.processing = processing
        self.device = torch.device(device)
        self.preprocessor = make_preprocessor(preprocess, device, frame_threads)  # a registry name: exact, open3d, ...

    def prepare(self, frame: RGBD | np.ndarray) -> Cloud:
        return prepare_checked(frame, self.processing, self.preprocessor)

    @torch.inference_mode()
    def run(self, clouds: Sequence[Cloud], noise: np.ndarray, exclusive: bool = False) -> BatchOutput:
        noise = check_noise(noise, len(clouds), self.config)
        watch = Stopwatch()
        with watch.stage("encoder"):
            tokens = self.policy.encode(collate(clouds, self.device), len(clouds), [c.coords for c in clouds])
        with watch.stage("transformer"):
            readout = self.policy.readout(tokens)
        with watch.stage("diffusion"):
            normalized = self.policy.action_decoder.predict_action(readout, torch.from_numpy(noise).to(self.device))
        return batch_output(normalized.cpu().numpy(), tokens.num_tokens, self.processing, watch.ms)
