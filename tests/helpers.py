"""Test helpers: free ports and real rise-serve processes on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from rise_serve.client.sim.server_process import free_port

GOLDEN_TOKEN = "s3cret-token"
GOLDEN_PREFIX = "rise/golden"
# The suite's shared server (conftest.golden_server). Admission by predicted wait is set out of
# reach (--max-wait-ms 600000): tests check behaviour, not this machine's speed; the tests that
# check admission bring their own budget (deadline_ms) or their own server.
GOLDEN_SERVER_FLAGS = (
    "--token", GOLDEN_TOKEN,
    "--max-payload-mb", "6",
    "--queue", "8",
    "--max-batch", "4",
    "--max-delay-ms", "150",
    "--preprocess-threads", "2",
    "--max-wait-ms", "600000",
    "--body-timeout-s", "1",
    "--debug-views",  # for the /debug page's test in test_server.py
)  # fmt: skip


class ServerProcess:
    """`rise-serve` in a subprocess, with its log in a file; a context manager."""

    def __init__(
        self,
        ckpt: Path | None,
        log_dir: Path,
        *extra: str,
        http: bool = True,
        zenoh: bool = True,
        env: dict[str, str] | None = None,
        http_port: int | None = None,
        zenoh_port: int | None = None,
        zenoh_connect: str | None = None,
    ):
        self.http_port = (http_port or free_port()) if http else None
        # zenoh_connect: client mode behind a router (no listening port); otherwise peer mode on a free port
        self.zenoh_port = (zenoh_port or free_port()) if zenoh and zenoh_connect is None else None
        self.log_path = log_dir / f"server-{self.http_port or self.zenoh_port}-{time.monotonic_ns()}.log"
        args = [sys.executable, "-m", "rise_serve.server.cli", "--log-level", "INFO"]
        if ckpt is not None:
            args += ["--ckpt", str(ckpt)]
        args += ["--http", f"127.0.0.1:{self.http_port}"] if http else ["--no-http"]
        if not zenoh:
            args += ["--no-zenoh"]
        elif zenoh_connect is not None:
            args += ["--zenoh-connect", zenoh_connect]
        else:
            args += ["--zenoh-listen", f"tcp/127.0.0.1:{self.zenoh_port}"]
        self.args = [*args, *extra]
        self.env = {**os.environ, **(env or {})}
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self, wait_ready: bool = True, timeout: float = 300) -> ServerProcess:
        self._log = open(self.log_path, "w")  # noqa: SIM115  closed in stop()
        self.process = subprocess.Popen(self.args, stdout=self._log, stderr=subprocess.STDOUT, env=self.env)
        if wait_ready:
            self.wait_ready(timeout)
        return self

    def wait_ready(self, timeout: float = 300) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"rise-serve exited with {self.process.returncode}:\n{self.log()}")
            if self.http_port is None:
                if "ready: model" in self.log():
                    return
            else:
                try:
                    if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                        return
                except httpx.HTTPError:
                    pass
            time.sleep(0.2)
        raise TimeoutError(f"rise-serve not ready after {timeout} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def stop(self, timeout: float = 60) -> int:
        if self.process is None or self.process.poll() is not None:
            return self.process.returncode if self.process else 0
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()
        finally:
            self._log.close()

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def metric(server: ServerProcess, name: str, **labels: str) -> float:
    """Sum of the samples of `name` on the server's /metrics whose labels include `labels`."""
    total = 0.0
    for line in httpx.get(f"{server.url}/metrics", timeout=10).text.splitlines():
        if line.startswith("#"):
            continue
        key, _, value = line.rpartition(" ")
        metric_name, _, label_text = key.partition("{")
        if metric_name == name and all(f'{k}="{v}"' in label_text for k, v in labels.items()):
            total += float(value)
    return total


def downscaled(frame, step: int):
    """`frame` at 1/step of its resolution (every step-th pixel, intrinsics scaled), to keep requests cheap."""
    from rise_serve.protocol.frames import RGBD, Intrinsics

    k = frame.intrinsics
    return RGBD(
        color=frame.color[::step, ::step].copy(),
        depth=frame.depth[::step, ::step].copy(),
        intrinsics=Intrinsics(k.fx / step, k.fy / step, k.cx / step, k.cy / step),
        depth_scale=frame.depth_scale,
    )
