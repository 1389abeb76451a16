"""Start `rise-serve` (and `rise-train`) as child processes, as an operator would, from the client side."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServeProcess:
    """rise-serve on free loopback ports (HTTP and Zenoh), its output in `log`; a context manager."""

    def __init__(
        self,
        ckpt: Path | None,
        log: Path,
        key_prefix: str | None = "rise/sim-demo",
        extra: tuple[str, ...] = (),
        nice: int = 0,
    ):
        self.http_port, self.zenoh_port = free_port(), free_port()
        self.key_prefix, self.log = key_prefix, log
        self.args = [
            *(["nice", "-n", str(nice)] if nice else []),
            sys.executable,
            "-m",
            "rise_serve.server.cli",
            "--http",
            f"127.0.0.1:{self.http_port}",
            "--zenoh-listen",
            self.zenoh_endpoint,
            *(["--key-prefix", key_prefix] if key_prefix is not None else []),
            *(["--ckpt", str(ckpt)] if ckpt is not None else []),
            *extra,
        ]
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self, timeout_s: float = 1800.0) -> ServeProcess:
        """Start and wait until /readyz answers (a first start from a checkpoint exports it first)."""
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with self.log.open("w") as out:  # the child keeps its own descriptor
            self.process = subprocess.Popen(self.args, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"rise-serve exited with status {self.process.returncode}; see {self.log}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass  # not listening yet
            time.sleep(0.5)
        self.stop()
        raise TimeoutError(f"rise-serve was not ready after {timeout_s:.0f} s; see {self.log}")

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(60)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def __enter__(self) -> ServeProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def run_training(args: list[str], log: Path | None = None) -> None:
    """`rise-train ARGS` in a child process (its progress bar on this terminal unless `log` is given)."""
    command = [sys.executable, "-m", "rise_serve.model.train.cli", *args]
    if log is None:
        status = subprocess.run(command, check=False).returncode
    else:
        with log.open("w") as out:
            status = subprocess.run(command, stdout=out, stderr=subprocess.STDOUT, check=False).returncode
    if status != 0:
        raise RuntimeError(f"rise-train exited with status {status}" + (f"; see {log}" if log else ""))
