"""Prometheus metrics of one server (its own registry, so several servers can share a process)."""

from __future__ import annotations

from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

STAGES = ("queue_wait", "decode", "preprocess", "encoder", "transformer", "diffusion", "encode", "total")
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


@dataclass(frozen=True)
class ServerMetrics:
    registry: CollectorRegistry
    requests: Counter
    stage_seconds: Histogram
    queue_depth: Gauge
    refusals: Counter
    batch_size: Histogram
    ready: Gauge
    model_info: Gauge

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
            batch_size=Histogram(
                "rise_batch_size",
                "Frames per inference batch",
                buckets=tuple(range(1, max_batch + 1)),
                registry=registry,
            ),
            ready=Gauge("rise_ready", "1 once the model is loaded and warmed up", registry=registry),
            model_info=Gauge(
                "rise_model_info", "The served model", ["model_id", "model_name", "untrained"], registry=registry
            ),
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)
