"""Assembles a running server: bundle -> pipeline -> engine -> service -> front-ends.

The front-ends (HTTP, Zenoh, openpi's WebSocket: server/frontends/) claim their addresses
before the model loads (rise-serve's main); they serve from start(), are told when the model
is ready, and on a stop signal the server drains: every front-end
withdraws its readiness, the engine refuses new work and finishes what it admitted, then the
front-ends close.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path

from ..export.backends import create_pipeline
from ..export.cache import cache_root, resolve_bundle
from ..export.devices import require_device
from ..export.exporter import ExportSettings
from ..export.parity import synthetic_scene
from .config import ServeConfig
from .demo import demo_checkpoint, trained_demo_checkpoint
from .engine import Engine
from .frontends import FrontEnd, close_frontends
from .metadata import build_metadata
from .metrics import ServerMetrics
from .service import InferenceService

log = logging.getLogger("rise_serve.server")


class RiseServer:
    """The model behind `frontends`, which the caller opened first (frontends.open_frontends) and this stops."""

    def __init__(self, config: ServeConfig, frontends: list[FrontEnd]):
        self.config, self.frontends = config, frontends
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
        self._readiness = threading.Lock()  # warm-up's "ready" and a drain's "not ready" do not interleave

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the engine and serve on every front-end, then warm up."""
        self.engine.start()
        for frontend in self.frontends:
            frontend.start(self.service)
        log.info("front-ends: %s", ", ".join(f.name for f in self.frontends))
        threading.Thread(target=self._warm_up, name="rise-warmup", daemon=True).start()

    def _warm_up(self) -> None:
        scenes = [synthetic_scene(seed) for seed in range(min(2, self.config.engine.max_batch))]
        self.engine.warm_up(scenes)
        with self._readiness:
            if self.stopping.is_set():
                return
            self.ready.set()
            self.metrics.ready.set(1)
            for frontend in self.frontends:
                frontend.set_ready(True)
        log.info(
            "ready: model %s (%s), max batch %d",
            self.service.metadata.model_name,
            self.bundle.model_id[:12],
            self.config.engine.max_batch,
        )

    def begin_drain(self) -> None:
        """Stop being ready: every front-end withdraws its readiness, the engine refuses new work."""
        with self._readiness:
            if self.stopping.is_set():
                return
            self.stopping.set()
            self.ready.clear()
            self.metrics.ready.set(0)
            for frontend in self.frontends:
                frontend.set_ready(False)
        self.engine.stop_accepting()
        log.info("draining: finishing %d admitted request(s)", self.engine.pending)

    def stop(self) -> None:
        self.begin_drain()
        self.engine.shutdown()  # admitted work is answered before any front-end closes
        frontends, self.frontends = self.frontends, []  # stopped once
        close_frontends(frontends)
        log.info("stopped")

    # ------------------------------------------------------------ main loop
    def serve_forever(self) -> None:
        """Serve until SIGINT or SIGTERM, then drain and stop."""
        done = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: done.set())
        try:
            self.start()
            done.wait()
        finally:
            self.stop()
