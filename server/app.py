"""Assembles a running server: bundle -> pipeline -> engine -> service -> HTTP and Zenoh."""

from __future__ import annotations

import importlib.util
import logging
import signal
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

import uvicorn

from ..export.backends import create_pipeline
from ..export.cache import cache_root, resolve_bundle
from ..export.devices import require_device
from ..export.exporter import ExportSettings
from ..export.parity import synthetic_scene
from .config import ServeConfig
from .demo import demo_checkpoint, trained_demo_checkpoint
from .engine import Engine
from .http_app import create_app
from .listeners import Listeners
from .metadata import build_metadata
from .metrics import ServerMetrics
from .service import InferenceService

if TYPE_CHECKING:  # start() imports it, only when Zenoh is served
    from .zenoh_server import ZenohServer

log = logging.getLogger("rise_serve.server")


class RiseServer:
    """The model behind `listeners`, which the caller opened first (server/listeners.py) and this closes."""

    def __init__(self, config: ServeConfig, listeners: Listeners):
        self.config, self.listeners = config, listeners
        require_device(config.runtime.device)  # before a first-start export, which takes a while
        untrained = config.ckpt is None and config.untrained_demo
        if config.ckpt is not None:
            source = config.ckpt
        elif untrained:
            source = demo_checkpoint(cache_root() / "demo")
        else:
            source = trained_demo_checkpoint()
        settings = ExportSettings(preset="legacy-2024" if config.legacy_ranges else "official")
        self.bundle = resolve_bundle(Path(source), settings, progress=True)
        if untrained:
            log.warning(
                "serving the built-in DEMO model: untrained deterministic weights, its actions are "
                "meaningless; pass --ckpt for a real policy"
            )
        elif config.ckpt is None:
            log.info(
                "serving the built-in demo model, trained on simulated demonstrations (rise-sim pick task); "
                "pass --ckpt for your own policy"
            )
        self.metrics = ServerMetrics.create(config.engine.max_batch)
        self.pipeline = create_pipeline(self.bundle, config.runtime)
        self.engine = Engine(self.pipeline, config.engine, self.metrics)
        metadata = build_metadata(self.bundle, config.model_name, untrained, config.max_payload_bytes)
        self.service = InferenceService(self.engine, metadata, self.metrics, config.token, config.max_payload_bytes)
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self.zenoh_server: ZenohServer | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self.engine.start()
        if self.listeners.zenoh is not None:
            from .zenoh_server import ZenohServer

            c = self.config
            self.zenoh_server = ZenohServer(self.service, self.listeners.zenoh, c.prefix)
            log.info(
                "zenoh %s mode on %s, keys %s/{infer,metadata}, replica %s",
                c.zenoh_mode,
                ", ".join(c.zenoh_listen or c.zenoh_connect),
                c.prefix,
                self.zenoh_server.replica_id,
            )
        threading.Thread(target=self._warm_up, name="rise-warmup", daemon=True).start()

    def _warm_up(self) -> None:
        scenes = [synthetic_scene(seed) for seed in range(min(2, self.config.engine.max_batch))]
        self.engine.warm_up(scenes)
        if self.stopping.is_set():
            return
        self.ready.set()
        self.metrics.ready.set(1)
        if self.zenoh_server is not None:
            self.zenoh_server.set_ready(True)
        log.info(
            "ready: model %s (%s), max batch %d",
            self.service.metadata.model_name,
            self.bundle.model_id[:12],
            self.config.engine.max_batch,
        )

    def begin_drain(self) -> None:
        """Stop being ready: withdraw liveliness and refuse new work; admitted work finishes."""
        if self.stopping.is_set():
            return
        self.stopping.set()
        self.ready.clear()
        self.metrics.ready.set(0)
        if self.zenoh_server is not None:
            self.zenoh_server.set_ready(False)
        self.engine.stop_accepting()
        log.info("draining: finishing %d admitted request(s)", self.engine.pending)

    def stop(self) -> None:
        self.begin_drain()
        self.engine.shutdown()
        if self.zenoh_server is not None:
            self.zenoh_server.close()
        self.listeners.close()
        log.info("stopped")

    # ------------------------------------------------------------ main loop
    def serve_forever(self) -> None:
        self.start()
        try:
            if self.listeners.http is not None:
                self._run_http(self.listeners.http)
            else:
                self._wait_for_signal()
        finally:
            self.stop()

    def _wait_for_signal(self) -> None:
        done = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: done.set())
        done.wait()

    def _run_http(self, sock: socket.socket) -> None:
        host, port = sock.getsockname()[:2]
        app = create_app(self.service, self.ready.is_set, title=f"rise-serve: {self.service.metadata.model_name}")
        server = _DrainingUvicorn(
            uvicorn.Config(
                app,
                log_level="warning",
                loop=_best("uvloop", "auto"),
                http=_best("httptools", "auto"),
                timeout_graceful_shutdown=30,
            ),
            on_exit=self.begin_drain,
        )
        log.info("http on http://%s (docs at /docs)", f"[{host}]:{port}" if ":" in host else f"{host}:{port}")
        # uvicorn re-raises the stop signal after its own shutdown, through the handler that was
        # installed before it started: make that one drain, so stop() still runs and exits 0.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.begin_drain())
        server.run(sockets=[sock])


def _best(module: str, fallback: str) -> str:
    return module if importlib.util.find_spec(module) else fallback


class _DrainingUvicorn(uvicorn.Server):
    """uvicorn that tells the server to drain as soon as a stop signal arrives."""

    def __init__(self, config: uvicorn.Config, on_exit: Callable[[], None]):
        super().__init__(config)
        self._on_exit = on_exit

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        self._on_exit()
        super().handle_exit(sig, frame)
