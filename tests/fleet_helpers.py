"""Test helpers for fleets: rise-router processes and rise-serve replicas in client mode."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

from helpers import ServerProcess, free_port


class RouterProcess:
    """`rise-router` in a subprocess on a free loopback port, with its log in a file."""

    def __init__(self, log_dir: Path, *extra: str):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_path = log_dir / f"router-{self.port}.log"
        self.args = [sys.executable, "-m", "rise_serve.server.router", "--listen", self.endpoint, *extra]
        self.process: subprocess.Popen | None = None

    def start(self, timeout: float = 60) -> RouterProcess:
        self._log = open(self.log_path, "w")  # noqa: SIM115  closed in stop()
        self.process = subprocess.Popen(self.args, stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while "listening on" not in self.log():
            if self.process.poll() is not None:
                raise RuntimeError(f"rise-router exited with {self.process.returncode}:\n{self.log()}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"rise-router did not start in {timeout} s:\n{self.log()}")
            time.sleep(0.1)
        return self

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def stop(self, timeout: float = 30) -> int:
        if self.process is None:
            return 0
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()
        return self.process.returncode

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def replica_behind(router: RouterProcess, ckpt: Path, log_dir: Path, prefix: str, *extra: str) -> ServerProcess:
    """A rise-serve replica that connects to `router` without listening (client mode), with HTTP
    on a free port for /readyz and /metrics."""
    return ServerProcess(ckpt, log_dir, "--key-prefix", prefix, *extra, zenoh_connect=router.endpoint)
