"""Helpers shared by the benchmark scripts: locating data, summarising timings."""

from __future__ import annotations

import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

from rise_serve.client.sim.server_process import ServeProcess
from rise_serve.model import reference_data

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    found = reference_data.shared_dir()
    if found is None:
        raise SystemExit(f"reference data not found: set {reference_data.ENV} to the shared/ folder")
    return found


def default_frames() -> Path:
    return shared_dir() / "data" / "rgbd" / "anygrasp_tracking_1280x720"


def golden_checkpoint(path: Path) -> Path:
    """Write the deterministic official-layout weights (official-golden/make_weights.py) once."""
    if not path.exists():
        import importlib.util
        import json

        import torch

        folder = shared_dir() / "data" / "official-golden"
        spec = importlib.util.spec_from_file_location("make_weights", folder / "make_weights.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        state_dict, _ = module.make_state_dict(json.loads((folder / "keys_default.json").read_text()))
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(state_dict, path)
    return path


def package_at(ref: str, paths: list[str], name: str, parent: str = "rise_serve") -> ModuleType:
    """Files `paths` (repository-relative) of git commit `ref`, imported as a fresh package `name`.

    Imports between those files resolve inside the package; `from ..x` imports point at today's
    `parent`.x (files of model/sparse/ name rise_serve.model: their `..native` is today's, and so
    is the compiled library it loads). Raises CalledProcessError when git cannot give a file.
    """
    folder = Path(tempfile.mkdtemp(prefix=f"{name}-")) / name
    folder.mkdir()
    for path in paths:
        source = subprocess.run(["git", "-C", str(REPO), "show", f"{ref}:{path}"], capture_output=True, check=True)
        text = source.stdout.decode().replace("from ..", f"from {parent}.")
        (folder / Path(path).name).write_text(text)
    if not (folder / "__init__.py").exists():
        (folder / "__init__.py").write_text("")
    spec = importlib.util.spec_from_file_location(name, folder / "__init__.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def baseline_tree(ref: str, into: Path) -> Path:
    """Commit `ref` exported under `into`; returns the folder to put first on PYTHONPATH.

    The tree is exported with `git archive` and imported through a `rise_serve/` folder of links
    to its top-level folders, so a baseline runs on the same interpreter and packages.
    """
    source = into / "src"
    source.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(source)], input=archive, check=True)
    namespace = into / "ns" / "rise_serve"
    namespace.mkdir(parents=True)
    for folder in ("protocol", "model", "export", "server", "client"):
        if (source / folder).is_dir():
            (namespace / folder).symlink_to(source / folder)
    return namespace.parent


def cpu_line() -> str:
    """The CPU, its SIMD flags and the load average, printed with every benchmark table."""
    return f"cpu: {cpu_flags()}; load average {os.getloadavg()[0]:.1f}"


def cpu_flags() -> str:
    """The SIMD-relevant flags of this machine's CPU (from /proc/cpuinfo), for benchmark tables."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown (no /proc/cpuinfo)"
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    model = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")), "?")
    wanted = [f for f in flags if f.startswith(("avx", "amx", "fma", "f16c")) or f in ("sse4_2",)]
    return f"{model}, {os.cpu_count()} cpus: {' '.join(wanted)}"


def end_to_end(pipeline, frames: list, noise, exclusive: bool = False) -> dict[str, float]:
    """One batch, RGB-D in -> chunks out: ms per stage and in total (preprocessing timed here).
    exclusive: run it as rise-serve runs a batch that nothing else waits behind."""
    import time

    start = time.perf_counter()
    clouds = [pipeline.prepare(f) for f in frames]
    prep = (time.perf_counter() - start) * 1e3
    t = pipeline.run(clouds, noise, exclusive=exclusive).times
    total = (time.perf_counter() - start) * 1e3
    return {
        "preprocess": prep,
        "encoder": t.encoder,
        "transformer": t.transformer,
        "diffusion": t.diffusion,
        "total": total,
    }


def median(values: list[float]) -> float:
    return statistics.median(values)


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


# The key prefix client benchmarks serve under, whatever model they load.
BENCH_PREFIX = "rise/bench"


class Server(ServeProcess):
    """A rise-serve process on free loopback ports (for benchmarks); ckpt None serves the untrained
    official-size demo model (--untrained-demo), the size the benchmarks measure.

    nice > 0 runs it at a lower CPU priority, e.g. so that a robot-side loop on the same machine
    is measured as if the server ran elsewhere; cpus ("1") pins it to those cores, which
    separates it from a robot-side loop pinned to the others more strictly than nice does.
    """

    def __init__(
        self,
        ckpt: Path | None,
        *extra: str,
        log: Path = Path("/tmp/rise-bench/server.log"),
        ready_timeout: float = 1800,
        nice: int = 0,
        key_prefix: str | None = None,
        cpus: str | None = None,
    ):
        demo = () if ckpt is not None else ("--untrained-demo",)
        super().__init__(ckpt, log, key_prefix=key_prefix, extra=(*demo, "--log-level", "WARNING", *extra), nice=nice)
        if cpus is not None:  # every thread the server starts inherits the mask
            self.args = ["taskset", "-c", cpus, *self.args]
        try:
            self.start(ready_timeout)
        except (RuntimeError, TimeoutError) as exc:
            raise SystemExit(str(exc)) from exc


def run_rise_load(options: list[str], report: Path) -> dict:
    """rise-load with `options` (which must include --report `report`); the report's first result.
    Exit 1 (objectives missed) still has a report; anything else is the run failing."""
    done = subprocess.run(
        [sys.executable, "-m", "rise_serve.client.loadtest.cli", *options], capture_output=True, text=True
    )
    if done.returncode not in (0, 1):
        raise SystemExit(f"rise-load failed ({done.returncode}): {done.stderr}")
    return json.loads(report.read_text())["results"][0]
