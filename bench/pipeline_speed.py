"""Exported (ONNX) pipeline versus the eager PyTorch model, end to end on a real frame.

    python bench/pipeline_speed.py [--runs 10] [--batches 1 2 4 8]

Everything is measured in one process with the engines interleaved run by run, so the
ratios are fair on a noisy machine. Prints markdown tables: per-stage medians at batch 1,
throughput per batch size, bundle load time, and peak memory (one subprocess per engine).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common import default_frames, end_to_end, golden_checkpoint, median
from rise_serve.export.bundle import load_bundle
from rise_serve.export.exporter import ExportSettings, export_bundle
from rise_serve.export.runtime import OnnxPipeline, RuntimeOptions
from rise_serve.model.checkpoint import load_policy
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, noise_from_seed
from rise_serve.protocol.recordings.reader import RecordedFrames

WORK = Path("/tmp/rise-bench")


def bundles(ckpt: Path) -> dict[str, Path]:
    out = {}
    for design in ("unrolled", "step"):
        path = WORK / f"golden-{design}.rise"
        if not path.exists():
            export_bundle(ckpt, path, ExportSettings(design=design), progress=True)
        out[design] = path
    return out


def make_engine(name: str, ckpt: Path, paths: dict[str, Path], threads: int):
    if name == "eager":
        import torch

        torch.set_num_threads(threads)
        return EagerPipeline(load_policy(ckpt), ProcessingConfig())
    return OnnxPipeline(load_bundle(paths[name.split("-")[1]]), RuntimeOptions(threads=threads))


def diffusion_designs(ckpt: Path, engines: dict, runs: int) -> None:
    """Diffusion stage alone at batch 1: the candidate designs, interleaved."""
    import torch

    from rise_serve.export.exporter import _export_onnx
    from rise_serve.export.graphs import SamplerGraph
    from rise_serve.export.runtime import _session

    plain = WORK / "plain-unrolled.onnx"
    if not plain.exists():  # the model's own sampler traced as is, without the conditioning rewrite
        policy = load_policy(ckpt)
        _export_onnx(
            SamplerGraph(policy, fused=False),
            (torch.randn(2, 512), torch.randn(2, 20, 10)),
            plain,
            ["readout", "noise"],
            ["actions"],
            {"readout": {0: "b"}, "noise": {0: "b"}, "actions": {0: "b"}},
            17,
        )
    plain_session = _session(plain, engines["onnx-unrolled"].options)
    readout = np.random.default_rng(0).standard_normal((1, 512)).astype(np.float32)
    noise = noise_from_seed(0, 20, 10)[None]
    candidates = {
        "eager torch (model's sampler)": lambda: engines["eager"].policy.action_decoder.predict_action(
            torch.from_numpy(readout), torch.from_numpy(noise)
        ),
        "ONNX, U-Net step graph + DDIM loop in Python": lambda: engines["onnx-step"]._sample(readout, noise),
        "ONNX, unrolled sampler as traced": lambda: plain_session.run(None, {"readout": readout, "noise": noise}),
        "ONNX, unrolled sampler, conditioning hoisted (shipped)": lambda: engines["onnx-unrolled"]._sample(
            readout, noise
        ),
    }
    times: dict[str, list[float]] = {k: [] for k in candidates}
    with torch.inference_mode():
        for run in range(runs + 1):
            for name, fn in candidates.items():
                start = time.perf_counter()
                fn()
                if run:
                    times[name].append((time.perf_counter() - start) * 1e3)
    print(f"\n### Diffusion head alone, batch 1: median ms over {runs} runs (interleaved)\n")
    print("| design | ms |")
    print("|---|---|")
    for name, values in times.items():
        print(f"| {name} | {median(values):.1f} |")


def memory_child(name: str, ckpt: Path, paths: dict[str, Path], threads: int) -> None:
    engine = make_engine(name, ckpt, paths, threads)
    frame = RecordedFrames(default_frames()).frame(0)
    for _ in range(3):
        end_to_end(engine, [frame], noise_from_seed(0, 20, 10)[None])
    # VmHWM is per address space, so unlike ru_maxrss it does not inherit the parent's peak.
    status = Path("/proc/self/status").read_text()
    hwm_kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM"))
    print(json.dumps({"peak_rss_mb": hwm_kb / 1024}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--engines", nargs="+", default=["eager", "onnx-unrolled", "onnx-step"])
    p.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = p.parse_args()
    ckpt = golden_checkpoint(WORK / "golden.ckpt")
    paths = bundles(ckpt)
    if args.memory_child:
        memory_child(args.memory_child, ckpt, paths, args.threads)
        return

    load_ms = {}
    for design, path in paths.items():
        start = time.perf_counter()
        OnnxPipeline(load_bundle(path), RuntimeOptions(threads=args.threads))
        load_ms[design] = (time.perf_counter() - start) * 1e3
    engines = {name: make_engine(name, ckpt, paths, args.threads) for name in args.engines}
    recorded = RecordedFrames(default_frames())
    frames = [recorded.frame(i) for i in recorded.indices[:8]]
    noise = np.stack([noise_from_seed(i, 20, 10) for i in range(8)])

    # batch 1, interleaved
    stats = {name: [] for name in engines}
    for run in range(args.runs + 1):
        for name, engine in engines.items():
            row = end_to_end(engine, frames[:1], noise[:1])
            if run:
                stats[name].append(row)
    print(f"\n### Batch 1, frame 0, {args.threads} threads: median ms over {args.runs} runs (interleaved)\n")
    print("| engine | preprocess | encoder | transformer | diffusion | total | speed-up vs eager |")
    print("|---|---|---|---|---|---|---|")
    eager_total = median([r["total"] for r in stats["eager"]]) if "eager" in stats else None
    for name, rows in stats.items():
        med = {k: median([r[k] for r in rows]) for k in rows[0]}
        ratio = f"{eager_total / med['total']:.2f}x" if eager_total else "-"
        print(f"| {name} | " + " | ".join(f"{med[k]:.1f}" for k in med) + f" | {ratio} |")

    print("\n### Throughput (frames/s, median of runs; one encoder call and one call per ONNX model per batch)\n")
    print("| engine | " + " | ".join(f"batch {b}" for b in args.batches) + " |")
    print("|---|" + "---|" * len(args.batches))
    batch_runs = max(3, args.runs // 3)
    for name, engine in engines.items():
        cells = []
        for b in args.batches:
            times = [end_to_end(engine, frames[:b], noise[:b])["total"] for _ in range(batch_runs + 1)][1:]
            cells.append(f"{b / (median(times) / 1e3):.2f}")
        print(f"| {name} | " + " | ".join(cells) + " |")

    diffusion_designs(ckpt, engines, args.runs)

    print("\n### Bundle load (hash verification + sessions + encoder), ms\n")
    for design, ms in load_ms.items():
        print(f"- {design}: {ms:.0f} ms")

    print("\n### Peak resident memory after 3 inferences (separate process per engine)\n")
    for name in engines:
        out = subprocess.run(
            [sys.executable, __file__, "--memory-child", name, "--threads", str(args.threads)],
            capture_output=True,
            text=True,
            check=True,
        )
        print(f"- {name}: {json.loads(out.stdout.strip().splitlines()[-1])['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
