"""Test helpers: free ports and real rise-serve processes on loopback."""

from __future__ import annotations

import time
from pathlib import Path

import httpx

from rise_serve.client.sim.server_process import ServeProcess, free_port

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


class ServerProcess(ServeProcess):
    """`rise-serve` in a subprocess for a test: INFO logs in a fresh file under `log_dir`, no key prefix."""

    ready_timeout_s = 300.0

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
        port = http_port or zenoh_port or free_port()
        super().__init__(
            ckpt,
            log_dir / f"server-{port}-{time.monotonic_ns()}.log",
            key_prefix=None,
            extra=("--log-level", "INFO", *extra),
            http=http,
            zenoh=zenoh,
            zenoh_connect=zenoh_connect,
            http_port=http_port,
            zenoh_port=zenoh_port,
            env=env or {},
        )

    def wait_ready(self, timeout_s: float | None = None) -> None:
        try:
            super().wait_ready(timeout_s)
        except (RuntimeError, TimeoutError) as exc:  # the failing test shows what the server said
            raise type(exc)(f"{exc}:\n{self.log()}") from None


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


def reseal_manifest(root: Path) -> None:
    """After a test changed a bundle's files on purpose: the manifest's hashes, sizes and model_id
    for the files it lists now, so that the bundle verifies and only the change itself is tested."""
    import json

    from rise_serve.export.bundle import MANIFEST, model_id_for, sha256_file

    manifest = json.loads((root / MANIFEST).read_text())
    for name, entry in manifest["files"].items():
        entry.update(sha256=sha256_file(root / name), bytes=(root / name).stat().st_size)
    manifest["model_id"] = model_id_for({name: entry["sha256"] for name, entry in manifest["files"].items()})
    (root / MANIFEST).write_text(json.dumps(manifest))


def model_metadata(name: str = "fake", untrained: bool = True):
    """Metadata of a 20 x 10 model with no settings: for tests that need one attached or encoded."""
    from rise_serve.protocol.messages import ModelMetadata

    layout = tuple(f"a{i}" for i in range(10))
    return ModelMetadata("m" * 64, name, untrained, 20, 10, layout, "camera", {}, {}, {}, {})
