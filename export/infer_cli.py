"""rise-infer: one-shot RISE inference on one frame or point cloud, for debugging and parity checks."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ..client.recorded import RecordedFrames
from ..model.checkpoint import CheckpointError, checkpoint_processing, load_policy
from ..model.config import processing_preset
from ..model.inference import EagerPipeline, Pipeline, noise_from_seed
from ..model.policy import EmptyCloudError
from .bundle import BundleError, is_bundle
from .cache import resolve_bundle
from .exporter import ExportError, ExportSettings
from .runtime import OnnxPipeline, RuntimeOptions

DESCRIPTION = """\
Run a RISE checkpoint on one RGB-D frame (or a point cloud) and write the action chunk.

The output .npz holds `actions` [T, 10] (camera frame: xyz metres, rot6d = first two rows of
the rotation matrix, gripper width metres), `actions_normalized` [T, 10] (the raw policy
output in [-1, 1]) and `num_tokens`. With the same weights, frame and initial noise the
result equals the official RISE implementation's.

--ckpt takes a checkpoint or a bundle made by rise-export. By default the exported ONNX
pipeline runs; a checkpoint is exported on first use and cached (see --engine and
$RISE_SERVE_CACHE). --engine eager runs the PyTorch model directly (checkpoints only).
"""

EPILOG = """\
examples:
  rise-infer --ckpt policy_last.ckpt --frames recordings/run1 --index 0 --seed 0 --out chunk.npz
  rise-infer --ckpt policy_last.ckpt --cloud cloud.npy --noise noise.npy --out chunk.npz
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-infer", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--ckpt", required=True, type=Path, help="official RISE checkpoint, or a bundle directory")
    p.add_argument(
        "--engine",
        choices=("onnx", "eager"),
        default="onnx",
        help="onnx: exported bundle (default); eager: the PyTorch model (reference)",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--frames", type=Path, help="recorded-frame folder (color/, depth/, intrinsics.json)")
    source.add_argument("--cloud", type=Path, help="float32 [N, 6] .npy: camera-frame xyz metres + rgb in [0, 1]")
    p.add_argument("--index", type=int, default=0, help="frame number within --frames (color/{I:06d}.png)")
    noise = p.add_mutually_exclusive_group()
    noise.add_argument("--noise", type=Path, help="initial diffusion noise, float32 .npy [T, 10] or [1, T, 10]")
    noise.add_argument("--seed", type=int, default=0, help="seed for numpy-generated initial noise (default 0)")
    p.add_argument(
        "--legacy-ranges",
        action="store_true",
        help="normalisation ranges of checkpoints trained before Feb 2025 (translation +-0.35 m, z 0-0.7 m)",
    )
    p.add_argument("--nheads", type=int, help="attention heads, if the checkpoint was not trained with 8")
    p.add_argument("--num-action", type=int, help="action horizon, if the checkpoint was not trained with 20")
    p.add_argument("--threads", type=int, default=0, help="CPU threads for torch and ONNX Runtime (0 = all cores)")
    p.add_argument("--out", required=True, type=Path, help="output .npz")
    return p


def load_noise(path: Path, horizon: int, action_dim: int) -> np.ndarray:
    noise = np.load(path)
    if noise.ndim == 3 and noise.shape[0] == 1:
        noise = noise[0]
    if noise.shape != (horizon, action_dim) or noise.dtype != np.float32:
        raise ValueError(f"{path}: noise must be float32 [{horizon}, {action_dim}], got {noise.dtype} {noise.shape}")
    return noise


def build_pipeline(args: argparse.Namespace) -> Pipeline:
    preset = "legacy-2024" if args.legacy_ranges else "official"
    if args.engine == "eager":
        if is_bundle(args.ckpt):
            raise ValueError("--engine eager needs the checkpoint itself, not a bundle")
        if args.threads:
            torch.set_num_threads(args.threads)
        overrides = {k: v for k, v in (("nheads", args.nheads), ("num_action", args.num_action)) if v is not None}
        processing = checkpoint_processing(args.ckpt, processing_preset(preset))
        return EagerPipeline(load_policy(args.ckpt, **overrides), processing)
    settings = ExportSettings(preset=preset, nheads=args.nheads, num_action=args.num_action)
    bundle = resolve_bundle(args.ckpt, settings, progress=sys.stderr.isatty())
    return OnnxPipeline(bundle, RuntimeOptions(threads=args.threads))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        pipeline = build_pipeline(args)
        config = pipeline.config
        if args.noise is not None:
            noise = load_noise(args.noise, config.num_action, config.action_dim)
        else:
            noise = noise_from_seed(args.seed, config.num_action, config.action_dim)
        start = time.perf_counter()
        if args.frames is not None:
            source = RecordedFrames(args.frames).frame(args.index)
        else:
            source = np.load(args.cloud)
            if source.dtype != np.float32:
                raise ValueError(f"{args.cloud}: point cloud must be float32 [N, 6], got {source.dtype}")
        cloud = pipeline.prepare(source)
        preprocess_ms = (time.perf_counter() - start) * 1e3
        out = pipeline.run([cloud], noise[None])
    except (CheckpointError, BundleError, ExportError, EmptyCloudError, FileNotFoundError, ValueError) as exc:
        print(f"rise-infer: error: {exc}", file=sys.stderr)
        return 2
    chunk = out.chunks[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.out, actions=chunk.actions, actions_normalized=chunk.actions_normalized, num_tokens=chunk.num_tokens)
    times = out.times
    rows = [
        ("preprocess", preprocess_ms),
        ("encoder", times.encoder),
        ("transformer", times.transformer),
        ("diffusion", times.diffusion),
        ("total", preprocess_ms + times.total()),
    ]
    print(f"{len(cloud)} points, {chunk.num_tokens} tokens -> {args.out}")
    print(f"{'stage':<12} {'ms':>8}")
    for name, ms in rows:
        print(f"{name:<12} {ms:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
