"""Assembles a running server: front-ends first, then bundle -> pipeline -> engine, warmed up.

rise-serve's main claims every front-end's address before anything loads
(frontends.open_frontends: a busy or foreign address is one line and exit 2 within a second).
This serves on them at once while the model loads in the background, so from the first second
a client gets an answer: /healthz alive, /readyz 503 "starting", and every request (HTTP or
Zenoh) a structured `overloaded` error with a retry hint, never a refused connection or an empty
Zenoh reply. Readiness (the liveliness token, /readyz 200, openpi's WebSocket listening) follows
once the model is warmed up.

A stop signal drains: every front-end withdraws its readiness, new requests are answered
`overloaded` while the listeners stay open, admitted ones finish, --drain-grace-s passes; then
the front-ends close and the process exits. A second signal stops at once: the running batch
finishes, every other admitted request is answered 'overloaded' unrun.
"""

from __future__ import annotations

import gc
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ..export.cache import cache_root, resolve_bundle
from ..export.settings import ExportSettings
from .config import ServeConfig
from .frontends import FrontEnd, close_frontends
from .metadata import build_metadata
from .metrics import ServerMetrics
from .priority import describe_this_thread, lower_this_thread
from .robot_log import RobotLog
from .service import InferenceService

if TYPE_CHECKING:  # imported while loading: torch and the pipeline import behind the front-ends
    from .engine import Engine

log = logging.getLogger("rise_serve.server")

# An I/O thread waiting for the GIL gets it within this, not the default 5 ms, while preprocessing and the
# encoder hold it: refusals and replies go out sooner (refusal p99 ~15 % lower under overload, docs/benchmarks.md).
GIL_SWITCH_S = 0.001
DRAIN_TIMEOUT_S = 30


class RiseServer:
    """The model behind `frontends`, which the caller opened first (frontends.open_frontends) and this stops."""

    def __init__(self, config: ServeConfig, frontends: list[FrontEnd]):
        self.config, self.frontends = config, frontends
        self.metrics = ServerMetrics.create(config.engine.max_batch)
        self.robots = RobotLog(keep_views=config.debug_views)
        self.service = InferenceService(
            self.metrics, config.token, config.max_payload_bytes, config.max_frame_pixels, robots=self.robots
        )
        self.engine: Engine | None = None
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self.load_error: BaseException | None = None  # why loading failed; serve_forever re-raises it
        self._readiness = threading.Lock()  # warm-up's "ready" and a drain's "not ready" do not interleave
        self._stop = threading.Event()  # a stop signal, or a failed load
        self._hurry = threading.Event()  # a second stop signal: skip the rest of the drain
        self._drain_began = 0.0

    # ------------------------------------------------------------ lifecycle
    def state(self) -> str:
        if self.stopping.is_set():
            return "draining"
        return "ready" if self.ready.is_set() else "starting"

    def start(self) -> None:
        """Serve on every front-end (answering 'starting'), then load the model in the background."""
        sys.setswitchinterval(GIL_SWITCH_S)
        for frontend in self.frontends:
            frontend.start(self.service)
        log.info("front-ends: %s; loading the model", ", ".join(f.name for f in self.frontends))
        threading.Thread(target=self._load, name="rise-load-model", daemon=True).start()

    def _load(self) -> None:
        try:
            self._load_and_warm_up()
        except BaseException as exc:  # reported by serve_forever, which exits with status 2
            self.load_error = exc
            self._stop.set()

    def _load_and_warm_up(self) -> None:
        c = self.config
        started = time.monotonic()
        untrained = c.ckpt is None and c.untrained_demo
        from ..export.devices import require_device

        require_device(c.runtime.device)  # before a first-start export (or the demo model's file), which take a while
        # torch, onnxruntime and open3d import while the bundle's files are hashed (which frees the GIL)
        heavy = threading.Thread(target=_import_pipeline, name="rise-import", daemon=True)
        heavy.start()
        if c.ckpt is not None:
            source = c.ckpt
        elif untrained:
            from .demo import demo_checkpoint

            source = demo_checkpoint(cache_root() / "demo")
        else:
            from .demo import trained_demo_checkpoint

            source = trained_demo_checkpoint()
        settings = ExportSettings(preset="legacy-2024" if c.legacy_ranges else "official")
        bundle = resolve_bundle(Path(source), settings, progress=True)
        heavy.join()
        from ..export.backends import create_pipeline
        from ..export.parity import synthetic_scene
        from ..model.diagnostics import few_tokens_below
        from .engine import Engine

        if untrained:
            log.warning(
                "serving the built-in DEMO model: untrained deterministic weights, its actions are "
                "meaningless; pass --ckpt for a real policy"
            )
        elif c.ckpt is None:
            log.info(
                "serving the built-in demo model, trained on simulated demonstrations (rise-sim pick task); "
                "pass --ckpt for your own policy"
            )
        resolved = time.monotonic()
        # the runtimes' worker pools start from this thread, and inherit its priority
        lower_this_thread(c.engine.compute_priority, c.engine.compute_nice)
        log.info("compute threads run at %s (--compute-priority %s)", describe_this_thread(), c.engine.compute_priority)
        pipeline = create_pipeline(bundle, c.runtime)
        loaded = time.monotonic()
        engine = Engine(pipeline, c.engine, self.metrics, few_tokens=few_tokens_below(bundle.training))
        engine.start()
        self.engine = engine
        if self.stopping.is_set():
            return
        engine.warm_up([synthetic_scene(seed) for seed in range(min(2, c.engine.max_batch))])
        warmed = time.monotonic()
        self.service.attach(engine, build_metadata(bundle, c.model_name, untrained, c.max_payload_bytes))
        frozen = _freeze_loaded_objects()
        with self._readiness:
            if self.stopping.is_set():
                return
            self.ready.set()
            self.metrics.ready.set(1)
            for frontend in self.frontends:
                frontend.set_ready(True)
        log.info(
            "ready: model %s (%s), max batch %d; bundle and imports %.1f s, pipeline %.1f s, warm-up %.1f s "
            "(batch 1: %.0f ms); %d loaded objects kept out of garbage collection",
            c.model_name,
            bundle.model_id[:12],
            c.engine.max_batch,
            resolved - started,
            loaded - resolved,
            warmed - loaded,
            engine.times.batch(1) * 1e3,
            frozen,
        )

    def begin_drain(self) -> None:
        """Stop being ready: every front-end withdraws its readiness, the engine refuses new work."""
        with self._readiness:
            if self.stopping.is_set():
                return
            self._drain_began = time.monotonic()
            self.stopping.set()
            self.ready.clear()
            self.metrics.ready.set(0)
            for frontend in self.frontends:
                frontend.set_ready(False)
        if self.engine is not None:
            self.engine.stop_accepting()
            log.info("draining: finishing %d admitted request(s)", self.engine.pending)
        elif self.load_error is None:  # a failed load is said once, by the error that ends the process
            log.info("draining: no model loaded yet")

    def wait_drained(self, timeout: float = DRAIN_TIMEOUT_S) -> None:
        """Until admitted work is answered (at most `timeout`) and --drain-grace-s has passed, or a second signal."""
        until = time.monotonic() + timeout
        while self.engine is not None and not self._hurry.is_set() and time.monotonic() < until:
            if self.engine.wait_idle(0.1):
                break
        self._hurry.wait(max(0.0, self._drain_began + self.config.drain_grace_s - time.monotonic()))

    def stop(self) -> None:
        self.begin_drain()
        if self.engine is not None:
            # one drain budget in all (TimeoutStopSec and the pods' grace period are 45 s): what
            # wait_drained used of it is not granted again here
            left = max(0.0, self._drain_began + DRAIN_TIMEOUT_S - time.monotonic())
            if self._hurry.is_set():
                unrun = self.engine.abandon()
                log.info("second stop signal: stopping now; %d admitted request(s) answered 'overloaded' unrun", unrun)
            elif left == 0.0 and self.engine.pending:
                unrun = self.engine.abandon()  # they would be lost unanswered when the process exits
                log.warning(
                    "the drain took over %d s: %d admitted request(s) answered 'overloaded' unrun",
                    DRAIN_TIMEOUT_S,
                    unrun,
                )
            self.engine.shutdown(0.0 if self._hurry.is_set() else left)
        frontends, self.frontends = self.frontends, []  # stopped once
        close_frontends(frontends)
        log.info("stopped")

    # ------------------------------------------------------------ main loop
    def serve_forever(self) -> None:
        """Serve until a stop signal (then drain) or a failed model load (re-raised after stopping)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        try:
            self.start()
            self._stop.wait()
        finally:
            if self.load_error is None:
                self.begin_drain()
                self.wait_drained()  # the front-ends keep answering 'overloaded' meanwhile
            self.stop()
        if self.load_error is not None:
            raise self.load_error

    def _on_signal(self, *_: object) -> None:
        (self._hurry if self._stop.is_set() else self._stop).set()


def _freeze_loaded_objects() -> int:
    """Move every object alive now into the collector's permanent generation; returns how many.

    What loading made (torch, onnxruntime, open3d, the model: ~240 k tracked objects) lives as
    long as the server. A full collection walked all of it, stopping every thread while it did:
    80-110 ms, twice a minute under load on the development machine (docs/benchmarks.md), which
    is a refusal or a health check answered that much later. Frozen, it is never walked again;
    objects freed by their reference count still go at once. Loading's cyclic garbage is
    collected first, so that it is not kept for good.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def _import_pipeline() -> None:
    from ..export import backends, parity  # noqa: F401  (imported for their side: loaded modules)
    from . import engine  # noqa: F401
