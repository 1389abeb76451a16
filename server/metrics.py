"""Prometheus metrics of one server (its own registry, so several servers can share a process)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from ..protocol.diagnostics import Diagnostics, WarningCode

STAGES = ("queue_wait", "decode", "preprocess", "encoder", "transformer", "diffusion", "encode", "total")
MAX_ROBOT_LABELS = 100  # robots beyond this many share the label "other": series stay bounded
_KNOWN_CODES = frozenset(code.value for code in WarningCode)
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


@dataclass(frozen=True)
class ServerMetrics:
    registry: CollectorRegistry
    requests: Counter
    stage_seconds: Histogram
    queue_depth: Gauge
    refusals: Counter
    idle_admissions: Counter
    late_answers: Counter
    batch_size: Histogram
    exclusive_batches: Counter
    ready: Gauge
    model_info: Gauge
    input_warnings: Counter
    robot_labels: BoundedLabels = field(default_factory=lambda: BoundedLabels(MAX_ROBOT_LABELS))

    def count_warnings(self, robot_id: str, diagnostics: Diagnostics | None) -> tuple[str, ...]:
        """Count a reply's input warnings per code and robot; returns the codes (for the log line)."""
        if diagnostics is None or not diagnostics.warnings:
            return ()
        robot = self.robot_labels(robot_id)
        for code in diagnostics.codes:
            self.input_warnings.labels(code if code in _KNOWN_CODES else "other", robot).inc()
        return diagnostics.codes

    @classmethod
    def create(cls, max_batch: int) -> ServerMetrics:
        registry = CollectorRegistry()
        return cls(
            registry=registry,
            requests=Counter(
                "rise_requests",
                "Infer requests by transport and outcome (ok or an error code)",
                ["transport", "outcome"],
                registry=registry,
            ),
            stage_seconds=Histogram(
                "rise_stage_seconds",
                "Server time per request stage",
                ["stage"],
                buckets=_LATENCY_BUCKETS,
                registry=registry,
            ),
            queue_depth=Gauge("rise_queue_depth", "Requests admitted and not yet answered", registry=registry),
            refusals=Counter(
                "rise_refusals",
                "Requests refused 'overloaded' at arrival, by reason (predicted_wait, queue_full, starting, draining)",
                ["reason"],
                registry=registry,
            ),
            idle_admissions=Counter(
                "rise_idle_admissions",
                "Requests an idle server admitted although its estimates predicted them late (each one "
                "re-measures the service times; many of them mean the estimates were stale or the deadlines tight)",
                registry=registry,
            ),
            late_answers=Counter(
                "rise_late_answers",
                "Answers given after the time admission promised (deadline_ms or --max-wait-ms after receipt): "
                "the service-time estimates were too optimistic for this machine's load",
                registry=registry,
            ),
            batch_size=Histogram(
                "rise_batch_size",
                "Frames per inference batch",
                buckets=tuple(range(1, max_batch + 1)),
                registry=registry,
            ),
            exclusive_batches=Counter(
                "rise_exclusive_batches",
                "Batches that ran with nothing waiting behind them after a run no request came during: the ones "
                "whose diffusion head busy-waits under --spin alone",
                registry=registry,
            ),
            ready=Gauge("rise_ready", "1 once the model is loaded and warmed up", registry=registry),
            model_info=Gauge(
                "rise_model_info", "The served model", ["model_id", "model_name", "untrained"], registry=registry
            ),
            input_warnings=Counter(
                "rise_input_warnings",
                f"Input warnings in replies (docs/protocol.md) by code and robot (the first {MAX_ROBOT_LABELS} "
                "robots by name, the rest as 'other')",
                ["code", "robot"],
                registry=registry,
            ),
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)


class BoundedLabels:
    """Label values as given until `limit` distinct ones were seen, then "other" for new ones."""

    def __init__(self, limit: int):
        self.limit = limit
        self._seen: set[str] = set()
        self._lock = threading.Lock()

    def __call__(self, value: str) -> str:
        with self._lock:
            if value in self._seen:
                return value
            if len(self._seen) < self.limit:
                self._seen.add(value)
                return value
            return "other"
