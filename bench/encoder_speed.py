"""The sparse encoder against its arithmetic floor, old against new, in one run.

    python bench/encoder_speed.py [--runs 15] [--threads 1 2] [--frames 0 10 20 29] [--baseline-ref 7479b51]
    python bench/encoder_speed.py --threads 1 --clock cpu     # thread CPU time: steadier on a busy machine

Engines, interleaved run by run on the same clouds and weights (golden checkpoint):
  baseline  the encoder code of git ref --baseline-ref (dense 27-neighbour gather), loaded from git
  dense     today's kernel maps, dense gather + one GEMM per convolution (the CUDA default)
  pairs     today's kernel maps, gather-GEMM-scatter per kernel offset for every convolution
  auto      the default on the CPU: pairs, except direct for the 6-channel stem
  auto-torch  auto with the compiled sparse kernels off (model/sparse/sparse_kernel.c): kernel
            maps, duplicate removal and pooling in torch, the stem a dense gather, every pairs
            convolution torch's gather + per-offset products + scatter (the code before them)

The floor of a convolution is the time torch.mm needs, in this run and at this thread count,
for the multiply-adds of the kernel-map pairs actually present (`ConvWork.flops`): the faster
of one [pairs_k, C_in] x [C_in, C_out] product per kernel offset k with that offset's weights
(`ConvWork.gemm_shapes`) and the present FLOPs at the rate of the dense gather's single
[N_out, K * C_in] x [K * C_in, C_out] product. All layers run back to back in network order,
so the 57 MB of weights stream through the caches as they do in the network; see GemmFloor.

The encoder stage is collate (duplicate removal, coordinate manager) + ResNet14 + token
assembly, as the pipelines time it. Per-layer times include building that layer's map.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import numpy as np
import torch

from common import REPO, cpu_flags, golden_checkpoint, median, package_at, shared_dir
from rise_serve.model.allocator import retain_freed_memory
from rise_serve.model.batching import collate
from rise_serve.model.checkpoint import load_policy
from rise_serve.model.encoder import Sparse3DEncoder
from rise_serve.model.preprocess import Cloud
from rise_serve.model.sparse import SparseConv3d, SparsePool3d, sparse_kernel
from rise_serve.model.sparse.flops import ConvWork, conv_work, total_flops

WORK = Path("/tmp/rise-bench")
CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}
clock = time.perf_counter  # set from --clock


def load_baseline(ref: str):
    """model/sparse as of git `ref`, imported as a separate package (None if git cannot give it)."""
    try:
        names = subprocess.run(
            ["git", "-C", str(REPO), "ls-tree", "--name-only", ref, "model/sparse/"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        return package_at(ref, names, "baseline_sparse", parent="rise_serve.model")
    except (subprocess.CalledProcessError, FileNotFoundError):
        return None


def baseline_encoder(encoder: Sparse3DEncoder, old) -> Sparse3DEncoder:
    """A copy of `encoder` whose sparse conv and pool layers run the old package's code."""
    clone = copy.deepcopy(encoder)
    for module in clone.modules():
        if isinstance(module, SparseConv3d):
            module.__class__ = old.SparseConv3d
        elif isinstance(module, SparsePool3d):
            module.__class__ = old.SparsePool3d
    return clone


def baseline_collate(cloud: Cloud, old):
    coords = torch.from_numpy(np.concatenate([np.zeros((len(cloud), 1), np.int64), cloud.coords], axis=1))
    keep = old.quantize(coords).unique_rows
    return old.SparseTensor.from_unique(coords[keep], torch.from_numpy(cloud.feats)[keep])


def compiled_kernels_off() -> contextlib.AbstractContextManager:
    """`available()` False everywhere the sparse package asks it: its torch code runs."""
    return mock.patch.object(sparse_kernel, "available", lambda: False)


class Engine:
    def __init__(
        self, name: str, encoder: Sparse3DEncoder, make_input: Callable[[Cloud], object], compiled: bool = True
    ):
        self.name, self.encoder, self.make_input = name, encoder, make_input
        self.switch = contextlib.nullcontext if compiled else compiled_kernels_off
        # by class name: the baseline's layers are the old package's classes
        self.convs = [m for m in encoder.modules() if type(m).__name__ in ("SparseConv3d", "SparsePool3d")]

    def stage(self, cloud: Cloud) -> float:
        """Collate + encoder + tokens, ms."""
        with torch.inference_mode(), self.switch():
            start = clock()
            self.encoder(self.make_input(cloud), 1, [cloud.coords])
            return (clock() - start) * 1e3

    def layers(self, cloud: Cloud) -> list[float]:
        """ms per conv/pool layer (each includes building its kernel map), in call order."""
        times: list[float] = []
        started: list[float] = []
        handles = []
        for module in self.convs:
            handles.append(module.register_forward_pre_hook(lambda *_: started.append(clock())))
            handles.append(module.register_forward_hook(lambda *_: times.append((clock() - started.pop()) * 1e3)))
        try:
            with torch.inference_mode(), self.switch():
                self.encoder(self.make_input(cloud), 1, [cloud.coords])
        finally:
            for handle in handles:
                handle.remove()
        return times


class GemmFloor:
    """The encoder's present-pair arithmetic alone, back to back, with the real weights.

    For each convolution, in network order on contiguous inputs: (a) every kernel offset's
    [pairs_k, C_in] x [C_in, C_out] product with that offset's weights, and (b) the dense
    gather's one [N_out, K * C_in] x [K * C_in, C_out] product, whose rate, applied to the
    present FLOPs only, is the other way to reach them. The floor is the faster of (a) and
    the present FLOPs at (b)'s rate. Weights stream through the caches as in the network;
    nothing is gathered, scattered or looked up.
    """

    def __init__(self, work: list[ConvWork], kernels: list[torch.Tensor]):
        self.layers = []
        for w, kernel in zip(work, kernels, strict=True):
            weights = kernel.detach().reshape(-1, w.in_channels, w.out_channels)
            inputs, outputs = torch.randn(w.num_pairs, w.in_channels), torch.empty(w.num_pairs, w.out_channels)
            bounds = np.cumsum([0, *w.pairs]).tolist()
            blocks = [
                (inputs[lo:hi], weights[k], outputs[lo:hi])
                for k, lo, hi in zip(w.offsets, bounds[:-1], bounds[1:], strict=True)
            ]
            depth = len(w.offsets) * w.in_channels
            dense = (
                torch.randn(w.num_out, depth),
                weights[list(w.offsets)].reshape(depth, w.out_channels),
                torch.empty(w.num_out, w.out_channels),
            )
            self.layers.append((w, blocks, dense))

    def run(self) -> list[tuple[float, float]]:
        """ms per layer: (per-offset products, present FLOPs at the dense product's rate)."""
        out = []
        for w, blocks, (a, b, y) in self.layers:
            start = clock()
            for x, weights, result in blocks:
                torch.mm(x, weights, out=result)
            per_offset = (clock() - start) * 1e3
            start = clock()
            torch.mm(a, b, out=y)
            out.append((per_offset, (clock() - start) * 1e3 * w.flops / w.dense_flops))
        return out


def frame_clouds(indices: list[int]) -> dict[str, Cloud]:
    golden = np.load(shared_dir() / "data" / "official-golden" / "anygrasp_tracking_1280x720_0.npz")
    clouds = {"golden (frame 0)": Cloud(feats=golden["cloud"], coords=golden["coords"])}
    try:
        from common import default_frames
        from rise_serve.model.config import ProcessingConfig
        from rise_serve.model.preprocess import prepare_frame
        from rise_serve.protocol.recordings.reader import RecordedFrames
    except ImportError as exc:  # no open3d: the golden cloud alone
        print(f"(frames other than the golden cloud need preprocessing: {exc})")
        return clouds
    recorded = RecordedFrames(default_frames())
    for i in indices:
        if i:
            clouds[f"frame {i}"] = prepare_frame(recorded.frame(i), ProcessingConfig())
    return clouds


def layer_table(work: list[ConvWork], layer_ms: dict[str, list[float]], floors: list[float], via: list[str]) -> None:
    names = list(layer_ms)
    head = [
        "layer",
        "C_in->C_out",
        "k/s",
        "rows out",
        "pairs",
        "fill",
        "GFLOP present (dense)",
        "floor ms",
        "floor via",
    ]
    print("| " + " | ".join(head + [f"{n} ms" for n in names] + [f"{n}/floor" for n in names]) + " |")
    print("|" + "---|" * (len(head) + 2 * len(names)))
    for i, w in enumerate(work):
        cells = [layer_ms[n][i] for n in names]
        row = [
            w.name.removeprefix("cloud_encoder."),
            f"{w.in_channels}->{w.out_channels}",
            f"{w.kernel_size}/{w.stride}",
            str(w.num_out),
            str(w.num_pairs),
            f"{w.fill:.2f}",
            f"{w.flops / 1e9:.3f} ({w.dense_flops / 1e9:.3f})",
            f"{floors[i]:.2f}",
            via[i],
        ]
        print("| " + " | ".join(row + [f"{c:.2f}" for c in cells] + [f"{c / floors[i]:.1f}x" for c in cells]) + " |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=15, help="timed runs per engine and frame (after one warm-up)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to measure")
    p.add_argument("--frames", type=int, nargs="+", default=[0, 10, 20, 29], help="anygrasp frames (0 = golden)")
    p.add_argument("--baseline-ref", default="7479b51", help="git ref whose model/sparse is the baseline")
    p.add_argument(
        "--clock",
        choices=tuple(CLOCKS),
        default="wall",
        help="wall: elapsed time; cpu: this thread's CPU time, which a busy shared machine disturbs far less "
        "(only meaningful with --threads 1)",
    )
    args = p.parse_args()
    retain_freed_memory()  # as rise-serve runs the encoder
    global clock
    clock = CLOCKS[args.clock]
    if args.clock == "cpu" and args.threads != [1]:
        raise SystemExit("--clock cpu measures one thread: use it with --threads 1")
    print(f"CPU flags: {cpu_flags()}")
    print(f"clock: {args.clock}")
    encoder = load_policy(golden_checkpoint(WORK / "golden.ckpt")).sparse_encoder.eval()
    engines = []
    old = load_baseline(args.baseline_ref)
    if old is None:
        print(f"(baseline {args.baseline_ref} not available from git: skipped)")
    else:
        engines.append(
            Engine(f"baseline {args.baseline_ref}", baseline_encoder(encoder, old), lambda c: baseline_collate(c, old))
        )
    for strategy in ("dense", "pairs", "auto", "auto-torch"):
        clone = copy.deepcopy(encoder)
        for module in clone.modules():
            if isinstance(module, SparseConv3d):
                module.strategy = strategy.removesuffix("-torch")
        engines.append(Engine(strategy, clone, lambda c: collate([c]), compiled=not strategy.endswith("-torch")))
    clouds = frame_clouds(args.frames)
    first = next(iter(clouds.values()))
    work = {name: conv_work(encoder.cloud_encoder, collate([c])) for name, c in clouds.items()}
    kernels = [m.kernel for m in encoder.cloud_encoder.modules() if isinstance(m, SparseConv3d)]

    for threads in args.threads:
        torch.set_num_threads(threads)
        print(f"\n## {threads} thread(s)\n")
        stage = {(e.name, f): [] for e in engines for f in clouds}
        layers = {e.name: [] for e in engines}
        for run in range(args.runs + 1):
            for frame, cloud in clouds.items():
                for engine in engines:
                    ms = engine.stage(cloud)
                    if run:
                        stage[(engine.name, frame)].append(ms)
            for engine in engines:
                layer_run = engine.layers(first)
                if run:
                    layers[engine.name].append(layer_run)
        floors, via = {}, {}
        for frame, w in work.items():
            floor = GemmFloor(w, kernels)
            runs = [floor.run() for _ in range(args.runs + 1)][1:]
            both = [(median([r[i][0] for r in runs]), median([r[i][1] for r in runs])) for i in range(len(w))]
            floors[frame] = [min(pair) for pair in both]
            via[frame] = ["per-offset" if a <= b else "dense rate" for a, b in both]
        first_name = next(iter(clouds))
        conv_rows = [i for i, m in enumerate(engines[-1].convs) if type(m).__name__ == "SparseConv3d"]
        layer_ms = {name: [median([r[i] for r in runs]) for i in conv_rows] for name, runs in layers.items()}
        print(f"### Per convolution, {first_name}: median ms over {args.runs} runs\n")
        layer_table(work[first_name], layer_ms, floors[first_name], via[first_name])
        print(f"\n### Encoder stage per frame: median ms over {args.runs} runs (interleaved)\n")
        names = [e.name for e in engines]
        head = ["frame", "voxels", "GFLOP present (dense)", "conv floor ms"]
        print("| " + " | ".join(head + [f"{n} ms" for n in names] + [f"{n}/floor" for n in names]) + " |")
        print("|" + "---|" * (len(head) + 2 * len(names)))
        for frame, w in work.items():
            floor = sum(floors[frame])
            meds = [median(stage[(n, frame)]) for n in names]
            dense = sum(x.dense_flops for x in w)
            row = [frame, str(w[0].num_in), f"{total_flops(w) / 1e9:.2f} ({dense / 1e9:.2f})", f"{floor:.1f}"]
            print("| " + " | ".join(row + [f"{m:.1f}" for m in meds] + [f"{m / floor:.2f}x" for m in meds]) + " |")


if __name__ == "__main__":
    main()
