"""RGB-D preprocessing strategies side by side: open3d, exact (numpy replay), fast (torch).

    python bench/preprocess_speed.py [--runs 5] [--every 1] [--threads 1] [--no-actions]

One process, the three strategies interleaved frame by frame and run by run, so the ratios
are fair on a shared machine. Prints (markdown): the CPU, per-frame medians and their
ratios, bit-identity of exact against open3d on every frame (voxel rows and final cloud),
synthetic [N, 6] clouds, and fast mode's deviation from exact in normalised actions through
the eager model with the golden weights and the same noise.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from common import cpu_summary, default_frames, golden_checkpoint, median
from rise_serve.client.recorded import RecordedFrames
from rise_serve.model import preprocess_open3d
from rise_serve.model.backproject import backproject
from rise_serve.model.checkpoint import load_policy
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed
from rise_serve.model.preprocess import make_preprocessor
from rise_serve.model.voxel_grid import voxel_down_sample

STRATEGIES = ("open3d", "exact", "fast")
CONFIG = ProcessingConfig()


def timed(fn, *args) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn(*args)
    return (time.perf_counter() - start) * 1e3, out


def frame_timings(frames: RecordedFrames, indices: list[int], runs: int) -> dict[str, list[float]]:
    """Median ms per frame and strategy (one warm-up pass first)."""
    preprocessors = {name: make_preprocessor(name) for name in STRATEGIES}
    per_frame: dict[str, list[float]] = {name: [] for name in STRATEGIES}
    for index in indices:
        frame = frames.frame(index)
        samples: dict[str, list[float]] = {name: [] for name in STRATEGIES}
        for run in range(runs + 1):
            for name, prep in preprocessors.items():
                ms, _ = timed(prep.frame, frame, CONFIG)
                if run:
                    samples[name].append(ms)
        for name in STRATEGIES:
            per_frame[name].append(median(samples[name]))
    return per_frame


def bit_identity(frames: RecordedFrames, indices: list[int]) -> tuple[int, int]:
    """(frames whose voxel rows match open3d bit for bit and in order, frames whose cloud does)."""
    rows_equal = clouds_equal = 0
    exact, reference = make_preprocessor("exact"), make_preprocessor("open3d")
    for index in indices:
        frame = frames.frame(index)
        points, colors = backproject(frame, CONFIG.depth_trunc)
        ours = voxel_down_sample(points, colors, CONFIG.voxel_size)
        theirs = preprocess_open3d.down_sample(preprocess_open3d.rgbd_to_points(frame, CONFIG), CONFIG)
        rows_equal += np.array_equal(ours.points, theirs[0]) and np.array_equal(ours.colors, theirs[1])
        a, b = exact.frame(frame, CONFIG), reference.frame(frame, CONFIG)
        clouds_equal += np.array_equal(a.feats, b.feats) and np.array_equal(a.coords, b.coords)
    return rows_equal, clouds_equal


def synthetic(runs: int) -> list[tuple[str, dict[str, float]]]:
    rng = np.random.default_rng(0)
    cases = [("10 k points, ~10 k voxels", 10_000, 0.3), ("200 k points, ~190 k voxels", 200_000, 0.3)]
    cases += [("2 M points, ~50 k voxels (dense, random order)", 2_000_000, 0.03)]
    out = []
    for label, n, spread in cases:
        cloud = np.concatenate([rng.normal(scale=spread, size=(n, 3)), rng.random((n, 3))], 1).astype(np.float32)
        samples: dict[str, list[float]] = {name: [] for name in STRATEGIES}
        for run in range(runs + 1):
            for name in STRATEGIES:
                ms, _ = timed(make_preprocessor(name).points, cloud, CONFIG)
                if run:
                    samples[name].append(ms)
        out.append((label, {name: median(v) for name, v in samples.items()}))
    return out


def fast_deviation(frames: RecordedFrames, indices: list[int], ckpt: Path) -> list[tuple[int, float, int, int]]:
    """Per frame: max |fast - exact| of the normalised actions (same weights, same noise), tokens."""
    exact = EagerPipeline(load_policy(ckpt), CONFIG, preprocess="exact")
    fast = EagerPipeline(exact.policy, CONFIG, preprocess="fast")
    out = []
    for index in indices:
        frame = frames.frame(index)
        noise = noise_from_seed(1000 + index, 20, 10)[None]
        a = exact.run([exact.prepare(frame)], noise).chunks[0]
        b = fast.run([fast.prepare(frame)], noise).chunks[0]
        out.append(
            (index, float(np.abs(a.actions_normalized - b.actions_normalized).max()), a.num_tokens, b.num_tokens)
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=5, help="timed runs per frame and strategy (after one warm-up)")
    p.add_argument("--every", type=int, default=1, help="use every k-th frame of the shared set")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the fast strategy)")
    p.add_argument("--frames", type=Path, default=None, help="recorded-frame folder (default: the shared set)")
    p.add_argument("--ckpt", type=Path, default=Path("/tmp/rise-bench/golden.ckpt"))
    p.add_argument("--no-actions", action="store_true", help="skip fast mode's action deviation")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    frames = RecordedFrames(args.frames or default_frames())
    indices = frames.indices[:: args.every]
    print(f"CPU: {cpu_summary()}; torch threads {args.threads}; numpy single-threaded")

    per_frame = frame_timings(frames, indices, args.runs)
    print(f"\n### RGB-D frames ({len(indices)} frames, 1280x720): per-frame medians of {args.runs} runs, ms\n")
    print("| statistic | open3d | exact | fast | open3d / exact | open3d / fast |")
    print("|---|---|---|---|---|---|")
    ratios_exact = [o / e for o, e in zip(per_frame["open3d"], per_frame["exact"], strict=True)]
    ratios_fast = [o / f for o, f in zip(per_frame["open3d"], per_frame["fast"], strict=True)]
    for label, pick in (("median over frames", median), ("slowest frame", max), ("fastest frame", min)):
        cells = [f"{pick(per_frame[name]):.1f}" for name in STRATEGIES]
        print(f"| {label} | " + " | ".join(cells) + f" | {pick(ratios_exact):.2f}x | {pick(ratios_fast):.2f}x |")

    rows_equal, clouds_equal = bit_identity(frames, indices)
    print(f"\nexact vs open3d, bit for bit and in order: voxel rows {rows_equal}/{len(indices)} frames, ", end="")
    print(f"final clouds {clouds_equal}/{len(indices)} frames")

    print("\n### Synthetic [N, 6] clouds (array path), median ms\n")
    print("| cloud | open3d | exact | fast | open3d / exact |")
    print("|---|---|---|---|---|")
    for label, ms in synthetic(max(1, args.runs // 2)):
        cells = " | ".join(f"{ms[name]:.1f}" for name in STRATEGIES)
        print(f"| {label} | {cells} | {ms['open3d'] / ms['exact']:.2f}x |")

    if not args.no_actions:
        rows = fast_deviation(frames, indices, golden_checkpoint(args.ckpt))
        worst = max(rows, key=lambda r: r[1])
        print(
            "\n### fast vs exact: max |difference| of the normalised actions, per frame (golden weights, same noise)\n"
        )
        print("frames: " + ", ".join(f"{i}: {d:.2e}" for i, d, _, _ in rows))
        print(f"\nmax {worst[1]:.3e} (frame {worst[0]}), median {median([r[1] for r in rows]):.3e}; ", end="")
        print(f"token counts equal on {sum(a == b for _, _, a, b in rows)}/{len(rows)} frames")


if __name__ == "__main__":
    main()
