"""Helpers shared by the benchmark scripts: locating data, summarising timings."""

from __future__ import annotations

import os
import statistics
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    for candidate in (
        os.environ.get("RISE_SHARED_DIR"),
        *(parent / "shared" for parent in REPO.parents),
        "/work/shared",
    ):
        if candidate and (Path(candidate) / "data").is_dir():
            return Path(candidate)
    raise SystemExit("reference data not found: set RISE_SHARED_DIR to the shared/ folder")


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


def median(values: list[float]) -> float:
    return statistics.median(values)


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


class Server:
    """A rise-serve process on free loopback ports (for benchmarks); ckpt None serves the untrained
    official-size demo model (--untrained-demo), the size the benchmarks measure."""

    def __init__(
        self,
        ckpt: Path | None,
        *extra: str,
        log: Path = Path("/tmp/rise-bench/server.log"),
        ready_timeout: float = 1800,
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
        args += ["--ckpt", str(ckpt)] if ckpt is not None else ["--untrained-demo"]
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
