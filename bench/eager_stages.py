"""Per-stage time of the eager PyTorch RISE model on a real 1280x720 frame.

    python bench/eager_stages.py [--runs 7] [--threads 1 2]

Prints a markdown table of medians (ms) per stage and thread count.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from common import default_frames, golden_checkpoint, median
from rise_serve.model.checkpoint import load_policy
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed
from rise_serve.protocol.recordings.reader import RecordedFrames


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--frames", type=Path, default=None)
    p.add_argument("--ckpt", type=Path, default=Path("/tmp/rise-bench/golden.ckpt"))
    args = p.parse_args()
    frame = RecordedFrames(args.frames or default_frames()).frame(0)
    pipeline = EagerPipeline(load_policy(golden_checkpoint(args.ckpt)), ProcessingConfig())
    noise = noise_from_seed(0, 20, 10)[None]
    print("| threads | preprocess | encoder | transformer | diffusion | total |")
    print("|---|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        rows: dict[str, list[float]] = {k: [] for k in ("preprocess", "encoder", "transformer", "diffusion", "total")}
        for run in range(args.runs + 1):
            start = time.perf_counter()
            cloud = pipeline.prepare(frame)
            prep = (time.perf_counter() - start) * 1e3
            out = pipeline.run([cloud], noise)
            total = (time.perf_counter() - start) * 1e3
            if run == 0:
                continue  # warm-up
            for name, value in (
                ("preprocess", prep),
                ("encoder", out.times.encoder),
                ("transformer", out.times.transformer),
                ("diffusion", out.times.diffusion),
                ("total", total),
            ):
                rows[name].append(value)
        cells = " | ".join(f"{median(rows[k]):.1f}" for k in rows)
        print(f"| {threads} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
