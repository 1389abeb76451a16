"""The inference engine: bounded admission, preprocessing off the I/O threads, dynamic batching.

Requests are admitted only while fewer than `queue_size` are pending, so an overloaded server
answers `overloaded` at once instead of letting latency grow. Admitted requests are
preprocessed on a small thread pool (overlapping the current batch's inference) and then
batched by one worker thread that owns the pipeline: it takes the first ready request, waits
at most `max_delay_ms` for more, up to `max_batch`, and runs them as one batch.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..model.inference import Chunk, Pipeline, noise_from_seed
from ..model.policy import EmptyCloudError
from ..model.preprocess import Cloud
from ..protocol.wire import ErrorCode, InferRequest, ProtocolError, ServerTimings
from .config import EngineConfig
from .metrics import ServerMetrics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EngineResult:
    chunk: Chunk
    timings: ServerTimings


@dataclass
class _Job:
    request: InferRequest
    received: float  # time.monotonic() at receipt
    decode_ms: float
    future: Future
    cloud: Cloud | None = None
    ready_at: float = 0.0
    preprocess_ms: float = 0.0
    prep_wait_ms: float = 0.0

    def prepared_cloud(self) -> Cloud:
        if self.cloud is None:
            raise RuntimeError(f"request {self.request.request_id} was batched before it was preprocessed")
        return self.cloud

    def expired(self, now: float) -> bool:
        return self.request.deadline_ms is not None and (now - self.received) * 1e3 > self.request.deadline_ms

    def fail(self, code: ErrorCode, message: str) -> None:
        if not self.future.done():
            self.future.set_exception(ProtocolError(code, message, self.request.request_id))


class Engine:
    """Owns the pipeline; `submit` is thread-safe and never blocks on inference."""

    def __init__(self, pipeline: Pipeline, config: EngineConfig, metrics: ServerMetrics):
        self.pipeline, self.config, self.metrics = pipeline, config, metrics
        self._ready: queue.Queue[_Job | None] = queue.Queue()
        self._pending = 0
        self._lock = threading.Lock()
        self._accepting = False
        self._prep = ThreadPoolExecutor(config.preprocess_threads, thread_name_prefix="rise-preprocess")
        self._worker = threading.Thread(target=self._run_batches, name="rise-inference", daemon=True)

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._worker.start()

    def warm_up(self, frames: list[np.ndarray]) -> None:
        """Run the pipeline before serving, so the first robot does not pay for lazy setup."""
        config = self.pipeline.config
        clouds = [self.pipeline.prepare(points) for points in frames]
        for batch in sorted({1, min(len(clouds), self.config.max_batch)}):
            noise = np.stack([noise_from_seed(i, config.num_action, config.action_dim) for i in range(batch)])
            self.pipeline.run(clouds[:batch], noise)
        with self._lock:
            self._accepting = True

    def stop_accepting(self) -> None:
        with self._lock:
            self._accepting = False

    def shutdown(self, timeout: float = 30.0) -> None:
        """Refuse new work, finish what was admitted, stop the worker."""
        self.stop_accepting()
        deadline = time.monotonic() + timeout
        while self.pending and time.monotonic() < deadline:
            time.sleep(0.01)
        self._prep.shutdown(wait=True, cancel_futures=False)
        self._ready.put(None)
        self._worker.join(max(0.0, deadline - time.monotonic()))

    @property
    def pending(self) -> int:
        with self._lock:
            return self._pending

    @property
    def accepting(self) -> bool:
        with self._lock:
            return self._accepting

    # ------------------------------------------------------------ admission
    def submit(self, request: InferRequest, received: float, decode_ms: float) -> Future:
        """Future of an EngineResult; fails with ProtocolError (overloaded, deadline, empty, internal)."""
        config = self.pipeline.config
        if request.noise is not None and request.noise.shape != (config.num_action, config.action_dim):
            raise ProtocolError(
                ErrorCode.BAD_REQUEST,
                f"noise must be float32 [{config.num_action}, {config.action_dim}] for this model, "
                f"got {list(request.noise.shape)}",
                request.request_id,
            )
        with self._lock:
            if not self._accepting:
                raise ProtocolError(
                    ErrorCode.OVERLOADED, "server is starting or shutting down; retry shortly", request.request_id
                )
            if self._pending >= self.config.queue_size:
                raise ProtocolError(
                    ErrorCode.OVERLOADED,
                    f"{self._pending} requests are queued (limit {self.config.queue_size}); "
                    "retry later or add replicas",
                    request.request_id,
                )
            self._pending += 1
            self.metrics.queue_depth.set(self._pending)
        job = _Job(request=request, received=received, decode_ms=decode_ms, future=Future())
        job.future.add_done_callback(self._release)
        self._prep.submit(self._prepare, job)
        return job.future

    def _release(self, _: Future) -> None:
        with self._lock:
            self._pending -= 1
            self.metrics.queue_depth.set(self._pending)

    def _prepare(self, job: _Job) -> None:
        start = time.monotonic()
        job.prep_wait_ms = (start - job.received) * 1e3 - job.decode_ms  # receipt was before decoding
        if job.expired(start):
            job.fail(ErrorCode.DEADLINE_EXCEEDED, f"deadline of {job.request.deadline_ms} ms passed while queued")
            return
        try:
            job.cloud = self.pipeline.prepare(job.request.frame)
        except EmptyCloudError as exc:
            job.fail(ErrorCode.EMPTY_WORKSPACE, str(exc))
            return
        except Exception as exc:
            log.exception("request_id=%s preprocessing failed", job.request.request_id)
            job.fail(ErrorCode.INTERNAL, f"preprocessing failed: {type(exc).__name__}: {exc}")
            return
        job.ready_at = time.monotonic()
        job.preprocess_ms = (job.ready_at - start) * 1e3
        self._ready.put(job)

    # ------------------------------------------------------------ batching
    def _collect(self, first: _Job) -> list[_Job]:
        batch = [first]
        until = first.ready_at + self.config.max_delay_ms / 1e3
        while len(batch) < self.config.max_batch:
            remaining = until - time.monotonic()
            try:
                job = self._ready.get(timeout=remaining) if remaining > 0 else self._ready.get_nowait()
            except queue.Empty:
                break
            if job is None:  # shutdown marker: finish this batch first
                self._ready.put(None)
                break
            batch.append(job)
        return batch

    def _run_batches(self) -> None:
        while True:
            first = self._ready.get()
            if first is None:
                return
            batch = self._collect(first)
            now = time.monotonic()
            live = []
            for job in batch:
                if job.expired(now):
                    job.fail(
                        ErrorCode.DEADLINE_EXCEEDED, f"deadline of {job.request.deadline_ms} ms passed while queued"
                    )
                else:
                    live.append(job)
            if live:
                self._infer(live, now)

    def _infer(self, batch: list[_Job], start: float) -> None:
        config = self.pipeline.config
        noise = np.stack([self._noise(job, config.num_action, config.action_dim) for job in batch])
        self.metrics.batch_size.observe(len(batch))
        try:
            out = self.pipeline.run([job.prepared_cloud() for job in batch], noise)
        except Exception as exc:
            log.exception("batch of %d failed: %s", len(batch), [job.request.request_id for job in batch])
            for job in batch:
                job.fail(ErrorCode.INTERNAL, f"inference failed: {type(exc).__name__}: {exc}")
            return
        t = out.times
        for job, chunk in zip(batch, out.chunks, strict=True):
            if not np.isfinite(chunk.actions).all():
                job.fail(ErrorCode.INTERNAL, "the model produced non-finite actions; check the initial noise")
                continue
            timings = ServerTimings(
                queue_wait=job.prep_wait_ms + (start - job.ready_at) * 1e3,
                decode=job.decode_ms,
                preprocess=job.preprocess_ms,
                encoder=t.encoder,
                transformer=t.transformer,
                diffusion=t.diffusion,
                batch_size=len(batch),
            )
            job.future.set_result(EngineResult(chunk=chunk, timings=timings))

    @staticmethod
    def _noise(job: _Job, horizon: int, action_dim: int) -> np.ndarray:
        if job.request.noise is not None:
            return job.request.noise
        if job.request.seed is not None:
            return noise_from_seed(job.request.seed, horizon, action_dim)
        return np.random.default_rng().standard_normal((horizon, action_dim)).astype(np.float32)
