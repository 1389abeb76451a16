"""Helpers shared by the benchmark scripts: locating data, summarising timings."""

from __future__ import annotations

import os
import statistics
import subprocess
from pathlib import Path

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


def end_to_end(pipeline, frames: list, noise) -> dict[str, float]:
    """One batch, RGB-D in -> chunks out: ms per stage and in total (preprocessing timed here)."""
    import time

    start = time.perf_counter()
    clouds = [pipeline.prepare(f) for f in frames]
    prep = (time.perf_counter() - start) * 1e3
    t = pipeline.run(clouds, noise).times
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


class Server:
    """A rise-serve process on free loopback ports (for benchmarks); ckpt None serves the demo model.

    nice > 0 runs it at a lower CPU priority, e.g. so that a robot-side loop on the same machine
    is measured as if the server ran elsewhere.
    """

    def __init__(
        self,
        ckpt: Path | None,
        *extra: str,
        log: Path = Path("/tmp/rise-bench/server.log"),
        ready_timeout: float = 1800,
        nice: int = 0,
    ):
        import socket
        import subprocess
        import sys

        def port() -> int:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                return s.getsockname()[1]

        self.http_port, self.zenoh_port = port(), port()
        self.log = log
        log.parent.mkdir(parents=True, exist_ok=True)
        args = [
            *(["nice", "-n", str(nice)] if nice else []),
            sys.executable,
            "-m",
            "rise_serve.server.cli",
            "--http",
            f"127.0.0.1:{self.http_port}",
            "--zenoh-listen",
            f"tcp/127.0.0.1:{self.zenoh_port}",
            "--log-level",
            "WARNING",
        ]
        args += ["--ckpt", str(ckpt)] if ckpt is not None else []
        with log.open("w") as out:  # the child keeps its own copy of the descriptor
            self.process = subprocess.Popen([*args, *extra], stdout=out, stderr=subprocess.STDOUT)
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self._wait_ready(ready_timeout)

    def _wait_ready(self, timeout: float) -> None:
        import time

        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise SystemExit(f"rise-serve exited with {self.process.returncode}; see {self.log}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass  # not listening yet (a first start exports the model)
            time.sleep(0.5)
        self.process.terminate()
        raise SystemExit(f"rise-serve was not ready after {timeout:.0f} s; see {self.log}")

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(60)
