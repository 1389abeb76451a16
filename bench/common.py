"""Helpers shared by the benchmark scripts: locating data, summarising timings."""

from __future__ import annotations

import os
import statistics
from pathlib import Path

from rise_serve.client.sim.server_process import ServeProcess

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


class Server(ServeProcess):
    """A rise-serve process on free loopback ports (for benchmarks); ckpt None serves the untrained
    official-size demo model (--untrained-demo), the size the benchmarks measure."""

    def __init__(
        self,
        ckpt: Path | None,
        *extra: str,
        log: Path = Path("/tmp/rise-bench/server.log"),
        ready_timeout: float = 1800,
    ):
        demo = () if ckpt is not None else ("--untrained-demo",)
        super().__init__(ckpt, log, key_prefix=None, extra=(*demo, "--log-level", "WARNING", *extra))
        try:
            self.start(ready_timeout)
        except (RuntimeError, TimeoutError) as exc:
            raise SystemExit(str(exc)) from exc
