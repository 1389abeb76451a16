"""What rise-train's first run spends per frame before training: decoding and preprocessing.

    python bench/train_frames.py --data sim-data [--demos 10] [--rounds 3]

For the frames of the first --demos demonstrations, with the demo recipe's crop: PNG decoding
(colour and 16-bit depth) and the cloud made by `exact` (what serving uses: every voxel of the
view averaged, open3d's row order) and by `workspace` (what rise-train uses: the same rows in
pixel order, averaging only the voxels near the box). One thread, the strategies alternating
for --rounds rounds; a frame's time is its median. Also checks the two clouds have the same rows.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from PIL import Image

from common import cpu_flags, median
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.preprocess import make_preprocessor
from rise_serve.model.train.dataset import camera_intrinsics, depth_scale_for, scan
from rise_serve.protocol.frames import RGBD

STRATEGIES = ("exact", "workspace")


def recipe_processing(data: Path) -> ProcessingConfig:
    """The processing the demo recipe trains with, through rise-train's own flags and config."""
    from rise_serve.client.sim.recipe import DEMO_TRAIN_ARGS
    from rise_serve.model.train.cli import build_parser
    from rise_serve.model.train.config import TrainConfig
    from rise_serve.protocol.arguments import build_config

    argv = [*DEMO_TRAIN_ARGS, "--data", str(data), "--ckpt-dir", "unused"]
    return build_config(TrainConfig, build_parser().parse_args(argv)).processing


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="dataset root in the official layout")
    p.add_argument("--demos", type=int, default=10, help="demonstrations whose frames are timed")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds")
    args = p.parse_args()
    processing = recipe_processing(args.data)
    paths = []
    for demo in scan(args.data)[: args.demos]:
        k = camera_intrinsics(args.data / "calib" / demo.calib_timestamp, demo.serial)
        scale = depth_scale_for(demo.serial)
        paths += [(demo.camera / "color" / f"{t}.png", demo.camera / "depth" / f"{t}.png", k, scale)
                  for t in demo.timestamps]  # fmt: skip
    decode: list[float] = []
    times: dict[str, list[list[float]]] = {s: [[] for _ in paths] for s in STRATEGIES}
    frames = []
    for colour, depth, k, scale in paths:
        start = time.perf_counter()
        with Image.open(colour) as c, Image.open(depth) as d:
            frames.append(RGBD(np.asarray(c.convert("RGB")), np.asarray(d).astype(np.uint16), k, scale))
        decode.append(time.perf_counter() - start)
    preprocessors = {s: make_preprocessor(s) for s in STRATEGIES}
    same = True
    for _ in range(args.rounds):
        for name, preprocessor in preprocessors.items():
            for i, frame in enumerate(frames):
                start = time.perf_counter()
                preprocessor.frame(frame, processing)
                times[name][i].append(time.perf_counter() - start)
    for frame in frames:
        exact, workspace = (preprocessors[s].frame(frame, processing) for s in STRATEGIES)
        a, b = (c.feats[np.lexsort(c.feats.T[::-1])] for c in (exact, workspace))
        same &= bool(np.array_equal(a, b))
    per_frame = {name: median([median(t) for t in ts]) * 1000 for name, ts in times.items()}
    print(f"CPU flags: {cpu_flags()}")
    print(f"{len(frames)} frames of {args.demos} demonstrations in {args.data}, demo recipe crop, one thread")
    print("| step | ms per frame (median) |")
    print("|---|---|")
    print(f"| PNG decode (colour + depth) | {median(decode) * 1000:.1f} |")
    for name in STRATEGIES:
        print(f"| {name} cloud | {per_frame[name]:.1f} |")
    print(f"exact / workspace: {per_frame['exact'] / per_frame['workspace']:.2f}x; same rows up to order: {same}")


if __name__ == "__main__":
    main()
