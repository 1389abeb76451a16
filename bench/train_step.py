"""One rise-train step of the demo recipe, today's code against a git ref's, in one run.

    python bench/train_step.py --data sim-data [--ref b9fd700] [--steps 10] [--rounds 2] [--noise-samples 8]
                               [--also-noise-samples 4]

Each engine is a fresh process on the same data and recipe (each tree's client/sim/recipe.py,
with --noise-samples set the same for both, so the same batches, weights and noise): `now` is
this checkout, `baseline` the tree of `--ref` (exported with git archive). Processes alternate
round by round so that a change in the machine's load hits both. Every step is timed in four
parts through each version's own `Trainer`: making the batch (samples and augmentation), the
forward loss (collate, encoder, transformer, U-Net over the noise draws), backward, and the
optimiser. The first two steps of a process are warm-up. The preprocessed frames come from the
rise-serve cache (the first process fills it).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import REPO, baseline_tree, cpu_line, median

PARTS = ("batch", "forward", "backward", "optimiser")
WARMUP = 2


def worker(data: Path, steps: int, noise_samples: int) -> None:
    import torch

    from rise_serve.client.sim.recipe import DEMO_TRAIN_ARGS
    from rise_serve.model.train.cli import build_parser
    from rise_serve.model.train.config import TrainConfig
    from rise_serve.model.train.trainer import Trainer
    from rise_serve.protocol.arguments import build_config

    argv = [*DEMO_TRAIN_ARGS, "--data", str(data), "--ckpt-dir", tempfile.mkdtemp(), "--no-progress"]
    argv += ["--noise-samples", str(noise_samples)]
    trainer = Trainer(build_config(TrainConfig, build_parser().parse_args(argv)))
    trainer.policy.train()
    times: dict[str, list[float]] = {part: [] for part in PARTS}
    for step in range(WARMUP + steps):
        t0 = time.perf_counter()
        clouds, actions = trainer.batch(0, step)
        t1 = time.perf_counter()
        loss = trainer.loss(clouds, actions, torch.Generator().manual_seed(step))
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        trainer.optimizer.step()
        trainer.optimizer.zero_grad(set_to_none=True)
        t4 = time.perf_counter()
        if step >= WARMUP:
            for part, seconds in zip(PARTS, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                times[part].append(seconds * 1000)
    print(json.dumps({"times": times, "threads": torch.get_num_threads()}))


def run_engine(path: Path | None, args: argparse.Namespace, noise_samples: int) -> dict:
    env = None if path is None else {**os.environ, "PYTHONPATH": str(path)}
    command = [sys.executable, __file__, "--worker", "--data", str(args.data), "--steps", str(args.steps)]
    command += ["--noise-samples", str(noise_samples)]
    done = subprocess.run(command, env=env, cwd=REPO / "bench", check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="dataset in the official layout (rise-sim record)")
    parser.add_argument("--ref", default="b9fd700", help="git ref of the baseline (default: before the changes)")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per process (after 2 warm-up steps)")
    parser.add_argument("--rounds", type=int, default=2, help="processes per engine, alternating")
    parser.add_argument(
        "--also-noise-samples", type=int, default=None, help="also time today's code at this --noise-samples"
    )
    parser.add_argument(
        "--noise-samples", type=int, default=8, help="--noise-samples of both engines (default 8, as at the baseline)"
    )
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.data = args.data.resolve()
    if args.worker:
        worker(args.data, args.steps, args.noise_samples)
        return
    with tempfile.TemporaryDirectory() as scratch:
        engines: dict[str, tuple[Path | None, int]] = {
            "baseline": (baseline_tree(args.ref, Path(scratch)), args.noise_samples),
            "now": (None, args.noise_samples),  # the installed package: this checkout
        }
        if args.also_noise_samples:
            engines[f"now, noise-samples {args.also_noise_samples}"] = (None, args.also_noise_samples)
        results: dict[str, dict[str, list[float]]] = {name: {p: [] for p in PARTS} for name in engines}
        threads: set[int] = set()
        for round_index in range(args.rounds):
            for name, (path, noise_samples) in engines.items():
                print(f"round {round_index + 1}/{args.rounds}: {name}", file=sys.stderr, flush=True)
                result = run_engine(path, args, noise_samples)
                threads.add(result["threads"])
                for part, values in result["times"].items():
                    results[name][part].extend(values)
    print(
        f"\n{cpu_line()}; torch threads: {sorted(threads)}; recipe: client/sim/recipe.py with --noise-samples "
        f"{args.noise_samples}; baseline ref {args.ref}"
    )
    print(f"medians over {args.rounds} x {args.steps} steps, ms\n")
    print("| engine | " + " | ".join(PARTS) + " | step | steps/s | vs baseline |")
    print("|---|" + "---|" * (len(PARTS) + 3))
    base_total = sum(median(results["baseline"][p]) for p in PARTS)
    for name, parts in results.items():
        medians = [median(parts[p]) for p in PARTS]
        total = sum(medians)
        cells = " | ".join(f"{m:.1f}" for m in medians)
        print(f"| {name} | {cells} | {total:.1f} | {1000 / total:.2f} | {base_total / total:.2f}x |")


if __name__ == "__main__":
    main()
