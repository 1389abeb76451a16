"""RGB-D preprocessing strategies side by side: open3d, exact (compiled voxel sums), exact-numpy, fast (torch).

    python bench/preprocess_speed.py [--runs 3] [--rounds 3] [--every 1] [--threads 1] [--no-actions]
    python bench/preprocess_speed.py --threads 2 --baseline-ref 3980dfa --no-actions   # exact then and now
    python bench/preprocess_speed.py --actions-only --draws 20 --threads 2   # fast mode's deviation, 600 pairs

Timing runs each strategy in its own process (open3d's OpenMP workers, which keep spinning
after a call, would otherwise slow whatever runs next), the processes alternating for
--rounds rounds; a frame's time is the median of all its runs. `exact` is the default exact
preprocessing (the compiled voxel sums of model/voxel_kernel.c), `exact-numpy` the numpy replay
it falls back to where no C compiler was found at install. Prints (markdown): the CPU and
load, per-frame medians and their ratios, bit-identity of both exact paths against open3d on
every frame (voxel rows and final cloud), synthetic [N, 6] clouds, and fast mode's deviation from
exact in normalised actions through the eager model with the golden weights and the same noise.
--baseline-ref adds the exact replay as of a git commit (its model/backproject.py, voxel_grid.py
and stl_hash_order.py, loaded from git) as one more alternating process, checked bit for bit
against today's.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from common import cpu_flags, default_frames, golden_checkpoint, median, package_at
from rise_serve.model import preprocess_open3d, voxel_kernel
from rise_serve.model.allocator import retain_freed_memory
from rise_serve.model.backproject import backproject
from rise_serve.model.checkpoint import load_policy
from rise_serve.model.cloud import finish_cloud
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed
from rise_serve.model.preprocess import make_preprocessor
from rise_serve.model.preprocess_exact import ExactPreprocessor
from rise_serve.model.voxel_grid import voxel_down_sample
from rise_serve.protocol.recordings.reader import RecordedFrames

STRATEGIES = ("open3d", "exact", "fast")  # the array path has no compiled form
FRAME_STRATEGIES = ("open3d", "exact", "exact-numpy", "fast")
CONFIG = ProcessingConfig()


def timed(fn, *args) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn(*args)
    return (time.perf_counter() - start) * 1e3, out


def baseline_exact(ref: str, threads: int):
    """The exact replay of git commit `ref`, as an object with `.frame`; with the helper thread
    today's exact uses at threads > 1 when that commit's voxel_means takes one."""
    package_at(ref, [f"model/{name}.py" for name in ("backproject", "voxel_grid", "stl_hash_order")], "baseline_exact")
    backproject_then = importlib.import_module("baseline_exact.backproject")
    voxel_grid_then = importlib.import_module("baseline_exact.voxel_grid")
    takes_helper = "helper" in inspect.signature(voxel_grid_then.voxel_means).parameters
    helper = ThreadPoolExecutor(max_workers=1) if takes_helper and threads > 1 else None

    class Then:
        def frame(self, frame, config: ProcessingConfig):
            blocks = backproject_then.FrameBlocks(frame, config.depth_trunc)
            grid = voxel_grid_then.Grid(*blocks.bounds(), config.voxel_size)
            extra = (helper,) if helper else ()
            means = voxel_grid_then.voxel_means(blocks, grid, *extra)
            return finish_cloud(means.points, means.colors, config)

    return Then()


def time_child(strategy: str, folder: Path, indices: list[int], runs: int, threads: int) -> None:
    """One process, one strategy: ms per run of every frame (after a warm-up), as JSON."""
    torch.set_num_threads(threads)
    retain_freed_memory()  # as rise-serve runs it, for every strategy
    frames = RecordedFrames(folder)
    if strategy.startswith("exact@"):
        prep = baseline_exact(strategy.split("@", 1)[1], threads)
        now = make_preprocessor("exact", threads=threads)
        first = frames.frame(indices[0])
        a, b = prep.frame(first, CONFIG), now.frame(first, CONFIG)
        if not (np.array_equal(a.feats, b.feats) and np.array_equal(a.coords, b.coords)):
            raise SystemExit(f"{strategy} and today's exact disagree on frame {indices[0]}")
    elif strategy == "exact-numpy":
        prep = ExactPreprocessor(threads, compiled=False)
    else:
        prep = make_preprocessor(strategy, threads=threads)
    out = {}
    for index in indices:
        frame = frames.frame(index)
        prep.frame(frame, CONFIG)
        out[index] = [timed(prep.frame, frame, CONFIG)[0] for _ in range(runs)]
    print(json.dumps(out))


def frame_timings(
    folder: Path, indices: list[int], runs: int, rounds: int, threads: int, strategies: tuple[str, ...]
) -> dict[str, list[float]]:
    """Median ms per frame and strategy over `rounds` alternating processes of `runs` runs each."""
    samples: dict[str, dict[int, list[float]]] = {name: {i: [] for i in indices} for name in strategies}
    for _ in range(rounds):
        for name in strategies:
            args = ["--time-child", name, "--frames", str(folder), "--runs", str(runs), "--threads", str(threads)]
            args += ["--indices", ",".join(map(str, indices))]
            out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, check=True)
            for index, values in json.loads(out.stdout.strip().splitlines()[-1]).items():
                samples[name][int(index)].extend(values)
    return {name: [median(samples[name][i]) for i in indices] for name in strategies}


def bit_identity(frames: RecordedFrames, indices: list[int]) -> tuple[int, int]:
    """(frames whose voxel rows match open3d bit for bit and in order, frames whose cloud does, by
    both exact paths)."""
    rows_equal = clouds_equal = 0
    exacts, reference = (make_preprocessor("exact"), ExactPreprocessor(compiled=False)), make_preprocessor("open3d")
    for index in indices:
        frame = frames.frame(index)
        points, colors = backproject(frame, CONFIG.depth_trunc)
        ours = voxel_down_sample(points, colors, CONFIG.voxel_size)
        theirs = preprocess_open3d.down_sample(preprocess_open3d.rgbd_to_points(frame, CONFIG), CONFIG)
        compiled = voxel_kernel.frame_voxel_means(frame, CONFIG.depth_trunc, CONFIG.voxel_size)
        rows_equal += all(
            np.array_equal(means.points, theirs[0]) and np.array_equal(means.colors, theirs[1])
            for means in (ours, compiled)
        )
        b = reference.frame(frame, CONFIG)
        clouds_equal += all(
            np.array_equal(a.feats, b.feats) and np.array_equal(a.coords, b.coords)
            for a in (exact.frame(frame, CONFIG) for exact in exacts)
        )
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


def fast_deviation(
    frames: RecordedFrames, indices: list[int], ckpt: Path, draws: int
) -> list[tuple[int, list[float], int, int]]:
    """Per frame: max |fast - exact| of the normalised actions (same weights, same noise) for each
    of `draws` noise draws (seed 1000 + frame, then + 1000 per draw), and both token counts."""
    exact = EagerPipeline(load_policy(ckpt), CONFIG, preprocess="exact")
    fast = EagerPipeline(exact.policy, CONFIG, preprocess="fast")
    out = []
    for index in indices:
        frame = frames.frame(index)
        noise = np.stack([noise_from_seed(1000 + index + 1000 * k, 20, 10) for k in range(draws)])
        a = exact.run([exact.prepare(frame)] * draws, noise).chunks
        b = fast.run([fast.prepare(frame)] * draws, noise).chunks
        moved = [float(np.abs(x.actions_normalized - y.actions_normalized).max()) for x, y in zip(a, b, strict=True)]
        out.append((index, moved, a[0].num_tokens, b[0].num_tokens))
    return out


def print_fast_deviation(rows: list[tuple[int, list[float], int, int]]) -> None:
    draws = len(rows[0][1])
    worst = max(rows, key=lambda r: max(r[1]))
    pairs = [m for _, moved, _, _ in rows for m in moved]
    print(
        f"\n### fast vs exact: max |difference| of the normalised actions, {len(rows)} frames x {draws} noise "
        "draws (golden weights, the same noise for both)\n"
    )
    print("per frame, worst draw: " + ", ".join(f"{i}: {max(m):.2e}" for i, m, _, _ in rows))
    print(
        f"\nover the {len(pairs)} (frame, draw) pairs: max {max(pairs):.3e} (frame {worst[0]}), "
        f"p99 {np.percentile(pairs, 99):.3e}, median {median(pairs):.3e}; "
        f"token counts equal on {sum(a == b for _, _, a, b in rows)}/{len(rows)} frames"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=3, help="timed runs per frame, strategy and round (after a warm-up)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds of one process per strategy")
    p.add_argument("--every", type=int, default=1, help="use every k-th frame of the shared set")
    p.add_argument("--threads", type=int, default=1, help="torch threads (fast) and one frame's threads (exact)")
    p.add_argument("--frames", type=Path, default=None, help="recorded-frame folder (default: the shared set)")
    p.add_argument("--ckpt", type=Path, default=Path("/tmp/rise-bench/golden.ckpt"))
    p.add_argument("--no-actions", action="store_true", help="skip fast mode's action deviation")
    p.add_argument(
        "--draws", type=int, default=1, help="noise draws per frame for fast mode's action deviation (default 1)"
    )
    p.add_argument("--actions-only", action="store_true", help="only fast mode's action deviation, no timing")
    p.add_argument("--baseline-ref", help="also time the exact replay of this git commit (e.g. 3980dfa)")
    p.add_argument("--time-child", help=argparse.SUPPRESS)
    p.add_argument("--indices", help=argparse.SUPPRESS)
    args = p.parse_args()
    folder = args.frames or default_frames()
    if args.time_child:
        time_child(args.time_child, folder, [int(i) for i in args.indices.split(",")], args.runs, args.threads)
        return
    torch.set_num_threads(args.threads)
    frames = RecordedFrames(folder)
    indices = frames.indices[:: args.every]
    print(f"CPU: {cpu_flags()}; torch threads and exact's frame threads {args.threads}")
    print(f"load average at start (1/5/15 min): {load_average()}")
    if args.actions_only:
        print_fast_deviation(fast_deviation(frames, indices, golden_checkpoint(args.ckpt), args.draws))
        return

    baseline = f"exact@{args.baseline_ref}" if args.baseline_ref else None
    strategies = FRAME_STRATEGIES + ((baseline,) if baseline else ())
    per_frame = frame_timings(folder, indices, args.runs, args.rounds, args.threads, strategies)
    total_runs = args.runs * args.rounds
    print(f"\n### RGB-D frames ({len(indices)} frames, 1280x720): per-frame medians of {total_runs} runs, ms\n")
    print("Each column on its own: median, min and max over the frames of the per-frame value.\n")
    columns = ("open3d", "exact", "exact-numpy", "fast", "open3d / exact", "exact-numpy / exact", "open3d / fast")
    print("| over frames | " + " | ".join(columns) + " |")
    print("|---|---|---|---|---|---|---|---|")
    ratios_exact = [o / e for o, e in zip(per_frame["open3d"], per_frame["exact"], strict=True)]
    ratios_numpy = [n / e for n, e in zip(per_frame["exact-numpy"], per_frame["exact"], strict=True)]
    ratios_fast = [o / f for o, f in zip(per_frame["open3d"], per_frame["fast"], strict=True)]
    for label, pick in (("median", median), ("min", min), ("max", max)):
        cells = [f"{pick(per_frame[name]):.1f}" for name in FRAME_STRATEGIES]
        ratios = (pick(ratios_exact), pick(ratios_numpy), pick(ratios_fast))
        print(f"| {label} | " + " | ".join(cells) + " | " + " | ".join(f"{r:.2f}x" for r in ratios) + " |")
    print(
        "\nopen3d / exact per frame: " + ", ".join(f"{i}: {r:.2f}" for i, r in zip(indices, ratios_exact, strict=True))
    )
    if baseline:
        then = [b / e for b, e in zip(per_frame[baseline], per_frame["exact"], strict=True)]
        print(
            f"\n{baseline} (same rows, checked): median {median(per_frame[baseline]):.1f} ms per frame against "
            f"{median(per_frame['exact']):.1f} ms today; {baseline} / exact per frame: median {median(then):.2f}x, "
            f"min {min(then):.2f}x, max {max(then):.2f}x"
        )

    rows_equal, clouds_equal = bit_identity(frames, indices)
    print(f"\nexact vs open3d, bit for bit and in order: voxel rows {rows_equal}/{len(indices)} frames, ", end="")
    print(f"final clouds {clouds_equal}/{len(indices)} frames (exact and exact-numpy both)")

    print("\n### Synthetic [N, 6] clouds (array path), median ms\n")
    print("| cloud | open3d | exact | fast | open3d / exact |")
    print("|---|---|---|---|---|")
    for label, ms in synthetic(max(1, args.runs // 2)):
        cells = " | ".join(f"{ms[name]:.1f}" for name in STRATEGIES)
        print(f"| {label} | {cells} | {ms['open3d'] / ms['exact']:.2f}x |")

    if not args.no_actions:
        print_fast_deviation(fast_deviation(frames, indices, golden_checkpoint(args.ckpt), args.draws))
    print(f"\nload average at end: {load_average()}")


def load_average() -> str:
    path = Path("/proc/loadavg")
    return " ".join(path.read_text().split()[:3]) if path.exists() else "?"


if __name__ == "__main__":
    main()
