"""The exported bundle against the eager PyTorch pipeline, and every model stage against its floor.

    python bench/pipeline_speed.py [--runs 9] [--threads 1 2] [--batch 8] [--system-malloc] [--no-as-filed]
                                   [--no-off]
    python bench/pipeline_speed.py --processes 5 --runs 5        # table 1 only, in 5 processes: median share

Everything is measured in one process, configurations interleaved run by run (table 1's runs
--pause-s apart), medians reported, so the ratios are fair on a shared, noisy machine. Prints
the CPU and four tables:

1. End to end at batch 1 (real 1280x720 frame 0, RGB-D in -> chunk out, exact preprocessing):
   eager, eager-as-filed, bundle and bundle-off at every thread count, per stage; the best
   thread count of each and each bundle's total as a share of each eager one's. Both bundles run
   a lone request as rise-serve does (an exclusive batch): `bundle` with its defaults (--spin
   alone: the diffusion head's workers busy-wait through an exclusive batch), `bundle-off` with
   --spin off (workers sleep between operators; --no-off skips it).
   `eager` is today's eager model, which shares the bundle's preprocessing and encoder;
   `eager-as-filed` is the eager pipeline issue 10 measured at the official pipeline's speed
   (open3d preprocessing, every sparse convolution a dense gather), the stand-in for the
   official eval script.
2. Floors: each model stage's arithmetic, the sgemm rate this machine reaches on exactly those
   products, the floor that gives and the bundle's measured / floor (as it runs a lone request;
   floors.py says what is counted). The products run alone interleaved with the stages, so both
   see the same load.
3. Batching: bundle frames/s at batch 1 and --batch, for the model stages (what a server batch
   runs, here as batches that others wait behind; preprocessing happens per request as frames
   arrive) and end to end, against the ceiling that the same products give sgemm (also
   interleaved).
4. Bundle load time and peak memory (one subprocess per engine).

The process keeps freed memory mapped, as rise-serve does (`model/allocator.py`); run it again
with --system-malloc for glibc's defaults.
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from common import cpu_flags, default_frames, end_to_end, golden_checkpoint, median
from floors import Floor, FloorTimer, Gemm, encoder_gemms, transformer_gemms, unet_gemms
from rise_serve.export.bundle import Bundle, load_bundle
from rise_serve.export.cache import resolve_bundle
from rise_serve.export.runtime import OnnxPipeline, RuntimeOptions
from rise_serve.model.allocator import retain_freed_memory
from rise_serve.model.checkpoint import load_policy
from rise_serve.model.config import ProcessingConfig
from rise_serve.model.inference import EagerPipeline, Pipeline, noise_from_seed
from rise_serve.model.sparse import SparseConv3d
from rise_serve.protocol.recordings.reader import RecordedFrames

WORK = Path("/tmp/rise-bench")
AS_FILED = "eager-as-filed"  # open3d preprocessing + dense-gather encoder: the eager pipeline
OFF = "bundle-off"  # --spin off: no worker busy-waits, not even through an exclusive batch
KINDS = ("eager", AS_FILED, "bundle", OFF)
BUNDLES = ("bundle", OFF)
STAGES = ("preprocess", "encoder", "transformer", "diffusion")
TARGETS = {"encoder": 3.0, "transformer": 2.0, "diffusion": 1.5}


@dataclass
class Engine:
    name: str
    pipeline: Pipeline
    threads: int
    exclusive: bool = False  # run as a batch that nothing else waits behind (a lone request)

    def end_to_end(self, frames: list, noise: np.ndarray, exclusive: bool | None = None) -> dict[str, float]:
        """RGB-D in, chunks out: ms per stage and in total; exclusive: None = the engine's."""
        torch.set_num_threads(self.threads)  # process-wide: set before every run of this engine
        return end_to_end(self.pipeline, frames, noise, self._exclusive(exclusive))

    def model(self, clouds: list, noise: np.ndarray, exclusive: bool | None = None) -> dict[str, float]:
        """The model stages alone on prepared clouds (what a server batch runs); exclusive: None = the engine's."""
        torch.set_num_threads(self.threads)
        start = time.perf_counter()
        t = self.pipeline.run(clouds, noise, exclusive=self._exclusive(exclusive)).times
        total = (time.perf_counter() - start) * 1e3
        return {"encoder": t.encoder, "transformer": t.transformer, "diffusion": t.diffusion, "total": total}

    def _exclusive(self, asked: bool | None) -> bool:
        return self.exclusive if asked is None else asked


def medians(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: median([r[k] for r in rows]) for k in rows[0]}


def interleaved(engines: list[Engine], runs: int, frames, noise, pause_s: float) -> dict[str, dict[str, float]]:
    rows: dict[str, list] = {e.name: [] for e in engines}
    for run in range(runs + 1):
        for e in engines:
            # Without a pause the engine after another one starts beside that one's winding-down
            # threads (torch's OpenMP workers spin a while after their last parallel region) and
            # its preprocessing pays ~2-3 ms for it; a lone request in a server starts from quiet.
            time.sleep(pause_s)
            row = e.end_to_end(frames, noise)
            if run:  # the first round warms up
                rows[e.name].append(row)
    return {name: medians(r) for name, r in rows.items()}


def end_to_end_table(
    engines: list[Engine], runs: int, frames, noise, pause_s: float
) -> tuple[dict[str, Engine], dict[str, float], dict[str, dict[str, float]]]:
    """Table 1; returns the best engine of each kind, the bundle's share (%) of each eager one and
    the best engines' stage medians (ms, with "total" and "threads")."""
    stats = interleaved(engines, runs, frames[:1], noise[:1], pause_s)
    best = {}
    for kind in KINDS:
        candidates = [e for e in engines if e.name.rsplit("-", 1)[0] == kind]
        if candidates:
            best[kind] = min(candidates, key=lambda e: stats[e.name]["total"])
    bases = [kind for kind in ("eager", AS_FILED) if kind in best]
    print(f"\n### 1. End to end, batch 1, frame 0: median ms over {runs} interleaved runs, {pause_s} s apart\n")
    shares = " | ".join(f"share of {kind} (best)" for kind in bases)
    print("| engine | threads | " + " | ".join(STAGES) + f" | total | {shares} |")
    print("|---|---|" + "---|" * (len(STAGES) + 1 + len(bases)))
    for e in engines:
        s = stats[e.name]
        mark = " (best)" if e in best.values() else ""
        cells = " | ".join(f"{s[k]:.1f}" for k in STAGES)
        share = " | ".join(f"{100 * s['total'] / stats[best[kind].name]['total']:.0f} %" for kind in bases)
        print(f"| {e.name}{mark} | {e.threads} | {cells} | {s['total']:.1f} | {share} |")
    shares = {}
    for bundle in (kind for kind in BUNDLES if kind in best):
        b = stats[best[bundle].name]["total"]
        for kind in bases:
            base = stats[best[kind].name]["total"]
            share = shares[f"{bundle} / {kind}"] = 100 * b / base
            print(
                f"\nBest of each: {bundle} {b:.1f} ms = {share:.1f} % of {kind} {base:.1f} ms "
                f"({base / b:.2f}x); target <= 30 %."
            )
    return best, shares, {kind: {**stats[e.name], "threads": e.threads} for kind, e in best.items()}


def across_processes(args: argparse.Namespace) -> None:
    """Table 1 in --processes separate processes: the eager baseline's time moves more between
    processes than within one (505-809 ms on the 2-vCPU EPYC), so report each process's share
    and their median."""
    child = [sys.executable, __file__, "--end-to-end-only", "--runs", str(args.runs), "--threads"]
    child += [str(t) for t in args.threads]
    child += (["--system-malloc"] if args.system_malloc else []) + (["--no-as-filed"] if args.no_as_filed else [])
    child += (["--no-off"] if args.no_off else []) + ["--pause-s", str(args.pause_s)]
    per_process: list[dict[str, float]] = []
    stages: list[dict[str, dict[str, float]]] = []
    for index in range(args.processes):
        out = json.loads(subprocess.run(child, capture_output=True, text=True, check=True).stdout.splitlines()[-1])
        per_process.append(out["shares"])
        stages.append(out["best"])
        print(f"process {index + 1}: " + ", ".join(f"{k} {v:.1f} %" for k, v in per_process[-1].items()), flush=True)
    print(f"\n### 1b. The bundle's share across {args.processes} processes ({args.runs} interleaved runs each)\n")
    print("| bundle / baseline | median share | min | max |")
    print("|---|---|---|---|")
    for kind in per_process[0]:
        values = [shares[kind] for shares in per_process]
        print(f"| {kind} | {median(values):.1f} % | {min(values):.1f} % | {max(values):.1f} % |")
    print("\nEach engine's best configuration by stage: median over the processes of their medians (ms)\n")
    print("| engine | threads (per process) | " + " | ".join(STAGES) + " | total |")
    print("|---|---|" + "---|" * (len(STAGES) + 1))
    for kind in stages[0]:
        threads = ",".join(str(int(run[kind]["threads"])) for run in stages)
        cells = " | ".join(f"{median([run[kind][k] for run in stages]):.1f}" for k in (*STAGES, "total"))
        print(f"| {kind} | {threads} | {cells} |")


def stage_gemms(engine: Engine, policy, clouds, noise) -> tuple[dict[str, list[Gemm]], float]:
    """Each model stage's products for these clouds, and how full the encoder's 3x3x3 maps are."""
    torch.set_num_threads(engine.threads)
    tokens = max(c.num_tokens for c in engine.pipeline.run(clouds, noise[: len(clouds)]).chunks)
    encoder, fill = encoder_gemms(engine.pipeline.encoder, clouds)
    batch = len(clouds)
    readout = torch.randn(batch, policy.config.hidden_dim)
    return {
        "encoder": encoder,
        "transformer": transformer_gemms(policy.config, batch, tokens),
        "diffusion": unet_gemms(policy.action_decoder, readout, torch.from_numpy(noise[:batch])),
    }, fill


def floor_table(engine: Engine, policy, frames, noise, runs: int, pause_s: float) -> dict[str, Floor]:
    """The model stages at batch 1, run interleaved with their products run alone, `pause_s`
    apart (as table 1's runs are), so that no worker still spinning after one runs beside the other."""
    clouds = [engine.pipeline.prepare(frames[0])]
    gemms, fill = stage_gemms(engine, policy, clouds, noise[:1])
    timers = {name: FloorTimer(g, engine.threads) for name, g in gemms.items()}
    stage_ms: dict[str, list[float]] = {name: [] for name in timers}
    for run in range(runs + 1):
        row = engine.model(clouds, noise[:1])
        for name, timer in timers.items():
            time.sleep(pause_s)
            timer.once()
            if run:
                stage_ms[name].append(row[name])
        time.sleep(pause_s)
    floors = {name: timer.result() for name, timer in timers.items()}
    print(f"\n### 2. Model stages against their floors, batch 1, {engine.threads} thread(s), {runs} interleaved runs\n")
    print(
        "| stage | GFLOP | sgemm GFLOP/s on these products (engine) | floor ms | bundle ms | measured / floor "
        "| target | hot-cache sgemm GFLOP/s | measured / hot floor |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, f in floors.items():
        ms = median(stage_ms[name])
        print(
            f"| {name} | {f.gflop:.3f} | {f.rate:.0f} ({f.engine}) | {f.ms:.1f} | {ms:.1f} | "
            f"{ms / f.ms:.2f} | <= {TARGETS[name]:.1f} | {f.hot_rate:.0f} | {ms / f.hot_ms:.2f} |"
        )
    print(f"\nThe encoder's 3x3x3 kernel maps are {100 * fill:.0f} % full (pairs present / output voxels x 27).")
    return floors


def batching_table(engine: Engine, policy, frames, noise, batch: int, runs: int) -> None:
    """Batch 1 against `batch`, per stage and end to end, interleaved with the products alone."""
    clouds = [engine.pipeline.prepare(f) for f in frames[:batch]]
    sizes = (1, batch)
    timers = {}
    for size in sizes:
        gemms, _ = stage_gemms(engine, policy, clouds[:size], noise[:size])
        timers[size] = {name: FloorTimer(g, engine.threads) for name, g in gemms.items()}
    model: dict[int, list[dict[str, float]]] = {size: [] for size in sizes}
    e2e: dict[int, list[float]] = {size: [] for size in sizes}
    for run in range(runs + 1):
        for size in sizes:
            row = engine.model(clouds[:size], noise[:size], exclusive=False)
            full = engine.end_to_end(frames[:size], noise[:size], exclusive=False)["total"]
            for timer in timers[size].values():
                timer.once(modes=("streamed",))
            if run:
                model[size].append(row)
                e2e[size].append(full)
    med = {size: medians(model[size]) for size in sizes}
    floor_ms = {size: {name: t.result().ms for name, t in timers[size].items()} for size in sizes}
    print(f"\n### 3. Batching, bundle, {engine.threads} thread(s): median of {runs} interleaved runs\n")
    print(f"| | ms per frame, batch 1 | ms per frame, batch {batch} | speed-up | sgemm alone on the same products |")
    print("|---|---|---|---|---|")

    def row(label: str, one: float, many: float, floor_one: float | None, floor_many: float | None) -> float:
        ceiling = f"{floor_one / floor_many * batch:.2f}x" if floor_one else ""
        speedup = one / (many / batch)
        print(f"| {label} | {one:.1f} | {many / batch:.1f} | {speedup:.2f}x | {ceiling} |")
        return speedup

    for name in ("encoder", "transformer", "diffusion"):
        row(name, med[1][name], med[batch][name], floor_ms[1][name], floor_ms[batch][name])
    floors1, floors_b = sum(floor_ms[1].values()), sum(floor_ms[batch].values())
    ratio = row("model stages (a server batch)", med[1]["total"], med[batch]["total"], floors1, floors_b)
    row("end to end, preprocessing included", median(e2e[1]), median(e2e[batch]), None, None)
    ceiling = batch * floors1 / floors_b
    print(
        f"\nBundle frames/s at batch {batch} over batch 1 (model stages): {ratio:.2f}x = {100 * ratio / ceiling:.0f} % "
        f"of the {ceiling:.2f}x that sgemm alone gets from batching the same products (target 1.6x)."
    )


def memory_child(name: str, ckpt: Path, bundle: Bundle, threads: int) -> None:
    engine = make_engines([name], ckpt, bundle, [threads])[0]
    frame = RecordedFrames(default_frames()).frame(0)
    for _ in range(3):
        engine.end_to_end([frame], noise_from_seed(0, 20, 10)[None])
    # VmHWM is per address space, so unlike ru_maxrss it does not inherit the parent's peak.
    status = Path("/proc/self/status").read_text()
    hwm_kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM"))
    print(json.dumps({"peak_rss_mb": hwm_kb / 1024}))


def as_filed(policy):
    """The eager model as issue 10 measured it (at the official pipeline's speed): every sparse
    convolution a dense 27-neighbour gather. Its kernel maps are today's, which are faster than
    that version's, so this baseline errs on the fast side."""
    clone = copy.deepcopy(policy)
    for module in clone.modules():
        if isinstance(module, SparseConv3d):
            module.strategy = "dense"
    return clone


def make_engines(kinds: list[str], ckpt: Path, bundle: Bundle, threads: list[int]) -> list[Engine]:
    engines = []
    policy = load_policy(ckpt) if any(k.startswith("eager") for k in kinds) else None
    for kind in kinds:
        for t in threads:
            if kind == "eager":
                pipeline = EagerPipeline(policy, ProcessingConfig(), frame_threads=t)
            elif kind == AS_FILED:
                pipeline = EagerPipeline(as_filed(policy), ProcessingConfig(), preprocess="open3d")
            else:  # rise-serve's options at these thread counts
                options = RuntimeOptions(threads=t, encoder_threads=t)
                pipeline = OnnxPipeline(bundle, replace(options, spin="off") if kind == OFF else options)
            engines.append(Engine(f"{kind}-{t}t", pipeline, t, exclusive=not kind.startswith("eager")))
    return engines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=9, help="measured runs per configuration (after one warm-up)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts to try for each engine")
    p.add_argument("--batch", type=int, default=8, help="batch size compared with batch 1")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    p.add_argument(
        "--system-malloc",
        action="store_true",
        help="leave glibc's malloc as it is (the baseline of the allocator A/B); by default freed memory is kept "
        "mapped, as rise-serve does (RuntimeOptions.retain_memory)",
    )
    p.add_argument(
        "--no-as-filed", action="store_true", help=f"skip {AS_FILED} (open3d preprocessing, dense-gather encoder)"
    )
    p.add_argument("--no-off", action="store_true", help=f"skip {OFF} (the bundle with --spin off)")
    p.add_argument(
        "--pause-s",
        type=float,
        default=0.3,
        help="idle seconds before each end-to-end run in table 1, so that no engine starts beside the previous "
        "one's winding-down threads (0: back to back, as before 2026-12-24)",
    )
    p.add_argument(
        "--processes",
        type=int,
        default=1,
        help="run only table 1, in this many separate processes one after another, and report the median share",
    )
    p.add_argument("--end-to-end-only", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = p.parse_args()
    allocator = "glibc defaults" if args.system_malloc or not retain_freed_memory() else "freed memory kept mapped"
    ckpt = golden_checkpoint(WORK / "golden.ckpt")
    # The cache key includes the exporter's graph revision, so a stale bundle is exported again.
    bundle = resolve_bundle(ckpt, cache=WORK / "bundles", progress=True)
    if args.memory_child:
        memory_child(args.memory_child, ckpt, bundle, args.threads[0])
        return
    if args.processes > 1:
        print(f"CPU: {cpu_flags()}\nmalloc: {allocator}", flush=True)
        across_processes(args)
        return

    print(f"CPU: {cpu_flags()}")
    print(f"malloc: {allocator}")
    print(
        f"torch {torch.__version__}, bundle {bundle.root.name} (graph revision "
        f"{bundle.manifest['export'].get('graph_revision', 1)})"
    )
    start = time.perf_counter()
    load_bundle(bundle.root)
    OnnxPipeline(bundle, RuntimeOptions(threads=args.threads[-1], encoder_threads=args.threads[-1]))
    load_ms = (time.perf_counter() - start) * 1e3

    kinds = [k for k in KINDS if not (args.no_as_filed and k == AS_FILED) and not (args.no_off and k == OFF)]
    engines = make_engines(kinds, ckpt, bundle, args.threads)
    recorded = RecordedFrames(default_frames())
    frames = [recorded.frame(i) for i in recorded.indices[: args.batch]]
    noise = np.stack([noise_from_seed(i, 20, 10) for i in range(args.batch)])
    best, shares, best_stages = end_to_end_table(engines, args.runs, frames, noise, args.pause_s)
    if args.end_to_end_only:
        print(json.dumps({"shares": shares, "best": best_stages}))
        return

    policy = best["eager"].pipeline.policy
    bundle_engine = best["bundle"]
    floor_table(bundle_engine, policy, frames, noise, args.runs, args.pause_s)
    batching_table(bundle_engine, policy, frames, noise, args.batch, max(3, args.runs // 2))

    print(f"\n### 4. Bundle load (hashes + sessions + encoder): {load_ms:.0f} ms")
    if not args.no_memory:
        print("\nPeak resident memory after 3 inferences (separate process per engine):\n")
        for kind in ("eager", "bundle"):
            out = subprocess.run(
                [sys.executable, __file__, "--memory-child", kind, "--threads", str(bundle_engine.threads)]
                + (["--system-malloc"] if args.system_malloc else []),
                capture_output=True,
                text=True,
                check=True,
            )
            print(f"- {kind}: {json.loads(out.stdout.strip().splitlines()[-1])['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
