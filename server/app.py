"""Assembles a running server: listeners first, then bundle -> pipeline -> engine, warmed up.

rise-serve's main binds the HTTP socket and opens the Zenoh session before anything loads
(server/listeners.py: a busy or foreign address is one line and exit 2 within a second). This
serves on them at once, while the model loads in the background, so from the first second a
client gets an answer: /healthz alive, /readyz 503 "starting", and every request (HTTP or Zenoh) a structured
`overloaded` error with a retry hint, never a refused connection or an empty Zenoh reply. The
liveliness token and /readyz 200 follow once the model is warmed up.

A stop signal drains: the liveliness token goes, /readyz turns 503 "draining", new requests
are answered `overloaded` on both transports, admitted ones finish; then the process exits.
"""

from __future__ import annotations

import importlib.util
import logging
import signal
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

import uvicorn

from ..export.cache import cache_root, resolve_bundle
from ..export.settings import ExportSettings
from .config import ServeConfig
from .http_app import create_app
from .listeners import Listeners
from .metadata import build_metadata
from .metrics import ServerMetrics
from .service import InferenceService

if TYPE_CHECKING:  # imported where used: Zenoh only when served, torch and the pipeline while loading
    from .engine import Engine
    from .zenoh_server import ZenohServer

log = logging.getLogger("rise_serve.server")
DRAIN_TIMEOUT_S = 30


class RiseServer:
    """The model behind `listeners`, which the caller opened first (server/listeners.py) and this closes."""

    def __init__(self, config: ServeConfig, listeners: Listeners):
        self.config, self.listeners = config, listeners
        self.metrics = ServerMetrics.create(config.engine.max_batch)
        self.service = InferenceService(self.metrics, config.token, config.max_payload_bytes, config.max_frame_pixels)
        self.engine: Engine | None = None
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self.load_error: BaseException | None = None  # why loading failed; serve_forever re-raises it
        self._drain_began = 0.0
        self._on_load_failure: Callable[[], None] = lambda: None
        self.zenoh_server: ZenohServer | None = None

    # ------------------------------------------------------------ lifecycle
    def state(self) -> str:
        if self.stopping.is_set():
            return "draining"
        return "ready" if self.ready.is_set() else "starting"

    def start(self) -> None:
        """Transports up (answering 'starting'), then the model loads in the background."""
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
        threading.Thread(target=self._load, name="rise-load-model", daemon=True).start()

    def _load(self) -> None:
        try:
            self._load_and_warm_up()
        except BaseException as exc:  # reported by serve_forever, which exits with status 2
            self.load_error = exc
            self._on_load_failure()

    def _load_and_warm_up(self) -> None:
        c = self.config
        started = time.monotonic()
        untrained = c.ckpt is None
        from ..export.devices import require_device

        require_device(c.runtime.device)  # before a first-start export (or the demo model's file), which take a while
        # torch, onnxruntime and open3d import while the bundle's files are hashed (which frees the GIL)
        heavy = threading.Thread(target=_import_pipeline, name="rise-import", daemon=True)
        heavy.start()
        if c.ckpt is None:
            from .demo import demo_checkpoint

            source = demo_checkpoint(cache_root() / "demo")
        else:
            source = c.ckpt
        settings = ExportSettings(preset="legacy-2024" if c.legacy_ranges else "official")
        bundle = resolve_bundle(Path(source), settings, progress=True)
        heavy.join()
        from ..export.backends import create_pipeline
        from ..export.parity import synthetic_scene
        from .engine import Engine

        if untrained:
            log.warning(
                "serving the built-in DEMO model: untrained deterministic weights, its actions are "
                "meaningless; pass --ckpt for a real policy"
            )
        resolved = time.monotonic()
        pipeline = create_pipeline(bundle, c.runtime)
        loaded = time.monotonic()
        engine = Engine(pipeline, c.engine, self.metrics)
        engine.start()
        self.engine = engine
        if self.stopping.is_set():
            return
        engine.warm_up([synthetic_scene(seed) for seed in range(min(2, c.engine.max_batch))])
        warmed = time.monotonic()
        self.service.attach(engine, build_metadata(bundle, c.model_name, untrained, c.max_payload_bytes))
        if self.stopping.is_set():
            return
        self.ready.set()
        self.metrics.ready.set(1)
        if self.zenoh_server is not None:
            self.zenoh_server.set_ready(True)
        log.info(
            "ready: model %s (%s), max batch %d; bundle and imports %.1f s, pipeline %.1f s, warm-up %.1f s "
            "(batch 1: %.0f ms)",
            c.model_name,
            bundle.model_id[:12],
            c.engine.max_batch,
            resolved - started,
            loaded - resolved,
            warmed - loaded,
            engine.times.batch(1) * 1e3,
        )

    def begin_drain(self) -> None:
        """Stop being ready: withdraw liveliness and refuse new work; admitted work finishes."""
        if self.stopping.is_set():
            return
        self._drain_began = time.monotonic()
        self.stopping.set()
        self.ready.clear()
        self.metrics.ready.set(0)
        if self.zenoh_server is not None:
            self.zenoh_server.set_ready(False)
        if self.engine is not None:
            self.engine.stop_accepting()
            log.info("draining: finishing %d admitted request(s)", self.engine.pending)
        else:
            log.info("draining: no model loaded yet")

    def wait_drained(self, timeout: float = DRAIN_TIMEOUT_S) -> None:
        """Until admitted work is answered (at most `timeout`) and --drain-grace-s has passed."""
        if self.engine is not None:
            self.engine.wait_idle(timeout)
        time.sleep(max(0.0, self._drain_began + self.config.drain_grace_s - time.monotonic()))

    def stop(self) -> None:
        self.begin_drain()
        if self.engine is not None:
            self.engine.shutdown(DRAIN_TIMEOUT_S)
        if self.zenoh_server is not None:
            self.zenoh_server.close()
        self.listeners.close()
        log.info("stopped")

    # ------------------------------------------------------------ main loop
    def serve_forever(self) -> None:
        """Serve until a stop signal (then drain) or a failed model load (re-raised after stopping)."""
        self.start()
        try:
            if self.listeners.http is not None:
                self._run_http(self.listeners.http)
            else:
                self._wait_for_signal()
        finally:
            if self.load_error is None:
                self.begin_drain()
                self.wait_drained()  # Zenoh-only: keep answering 'overloaded' through the grace too
            self.stop()
        if self.load_error is not None:
            raise self.load_error

    def _wait_for_signal(self) -> None:
        done = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: done.set())
        self._on_load_failure = done.set
        if self.load_error is None:
            done.wait()

    def _run_http(self, sock: socket.socket) -> None:
        title = f"rise-serve: {self.config.model_name}"
        app = create_app(self.service, self.state, title=title, body_pause_s=self.config.body_timeout_s)
        server = _DrainingUvicorn(
            uvicorn.Config(
                app,
                log_level="warning",
                loop=_best("uvloop", "auto"),
                http=_best("httptools", "auto"),
                timeout_graceful_shutdown=DRAIN_TIMEOUT_S,
            ),
            drain=self.begin_drain,
            drained=self.wait_drained,
        )
        self._on_load_failure = server.exit_now
        host, port = sock.getsockname()[:2]
        address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        log.info("http on http://%s%s", address, "" if self.service.protected else " (docs at /docs)")
        # uvicorn re-raises the stop signal after its own shutdown, through the handler that was
        # installed before it started: make that one drain, so stop() still runs and exits 0.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.begin_drain())
        if self.load_error is None:
            server.run(sockets=[sock])


def _import_pipeline() -> None:
    from ..export import backends, parity  # noqa: F401  (imported for their side: loaded modules)
    from . import engine  # noqa: F401


def _best(module: str, fallback: str) -> str:
    return module if importlib.util.find_spec(module) else fallback


class _DrainingUvicorn(uvicorn.Server):
    """uvicorn that keeps accepting while the server drains, and stops once it has drained.

    On the first stop signal the server begins draining (new requests are answered
    'overloaded', /readyz turns 503) while uvicorn keeps its listener open; once the admitted
    requests are answered, uvicorn shuts down as usual. A second signal stops at once.
    """

    def __init__(self, config: uvicorn.Config, drain: Callable[[], None], drained: Callable[[], None]):
        super().__init__(config)
        self._drain, self._drained = drain, drained
        self._draining = False

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self._draining:
            super().handle_exit(sig, frame)
            return
        self._draining = True
        self._drain()

        def finish() -> None:
            self._drained()
            super(_DrainingUvicorn, self).handle_exit(sig, frame)

        threading.Thread(target=finish, name="rise-drain", daemon=True).start()

    def exit_now(self) -> None:
        self.should_exit = True
