"""The inference engine: admission by predicted latency, decoding and preprocessing off the I/O
threads, dynamic batching that keeps every admitted request's promise.

A request arrives as a parsed envelope (fields checked, images still encoded). Admission
predicts when it would be answered, from the engine's measured batch times (`ServiceTimes`)
and the requests already waiting (`planner`), and refuses it `overloaded` at once, with a
retry hint, if that is later than its `deadline_ms` (or --max-wait-ms without one); nothing is
decoded for a refused request. An admitted request is decoded and preprocessed on a small
thread pool while the current batch runs; one worker thread owns the pipeline and runs
batches. A request that arrives alone runs at once: the batch window (--max-delay-ms) is
spent only when another admitted request is expected to be ready within it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import NoReturn

import numpy as np

from ..export.view_scene import encoder_scene
from ..model.diagnostics import FEW_TOKENS, add_model_counts, measure_input
from ..model.inference import Pipeline, noise_from_seed
from ..model.policy import EmptyCloudError
from ..protocol.diagnostics import Diagnostics
from ..protocol.errors import internal_message
from ..protocol.scene import SCENE
from ..protocol.wire import ErrorCode, ProtocolError, RequestEnvelope, ServerTimings
from .config import EngineConfig
from .frame_checks import check_projection
from .jobs import Arrival, EngineResult, Job, State, batched_cloud, expired_message, lateness
from .metrics import ServerMetrics
from .planner import STARTING_RETRY_MS, Planned, finish_time, ready_times, retry_after_ms, take_batch
from .priority import lower_this_thread
from .service_times import ServiceTimes

log = logging.getLogger(__name__)

# Predicted waits are stretched by this before they are compared with a budget: each batch ahead of a
# request adds its own error, and a machine that slows down slows all of them at once.
WAIT_HEADROOM = 0.1
_MIN_WAIT_S = 0.0005  # a request due to be ready "now" is late: poll for it gently


class Engine:
    """Owns the pipeline; `submit` is thread-safe and never blocks on decoding or inference."""

    def __init__(
        self,
        pipeline: Pipeline,
        config: EngineConfig,
        metrics: ServerMetrics,
        clock: Callable[[], float] = time.monotonic,
        few_tokens: int = FEW_TOKENS,
    ):
        self.pipeline, self.config, self.metrics, self.clock = pipeline, config, metrics, clock
        self.few_tokens = few_tokens  # fewer tokens than this warn (the model's, few_tokens_below)
        self.times = ServiceTimes()
        self._cond = threading.Condition(threading.Lock())
        self._waiting: list[Job] = []  # admitted, not yet in a batch, in arrival order
        self._pending = 0  # admitted, not yet answered
        self._state = State.STARTING
        self._stopping = False
        self._worker_free = 0.0  # when the running batch is planned to end (read only while _running)
        self._running = 0  # size of the batch running now (0: none)
        self._arrivals = 0  # requests that reached admission so far, admitted or refused
        self._last_run_undisturbed = True  # no request reached admission while the last batch ran
        lowered = (config.compute_priority, config.compute_nice)
        self._prep = ThreadPoolExecutor(config.preprocess_threads, thread_name_prefix="rise-preprocess",
                                        initializer=lower_this_thread, initargs=lowered)  # fmt: skip
        self._worker = threading.Thread(target=self._run_batches, name="rise-inference", daemon=True)

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._worker.start()

    def warm_up(self, frames: list[np.ndarray]) -> None:
        """Run the pipeline before serving, so the first robot does not pay for lazy setup, and
        measure batch 1 and 2 after that first run, so admission has service times from the
        first request on. Where each batch size has a setup of its own (CUDA graphs), every size
        up to max_batch runs once too, so no batch pays it while robots wait."""
        config = self.pipeline.config
        clouds = [self.pipeline.prepare(points) for points in frames]
        measured = [1] + ([2] if self.config.max_batch >= 2 and len(clouds) >= 2 else [])
        # The first run of each way the pipeline runs a batch (exclusive, where that is a different
        # run, and shared) pays for lazy setup (allocations, kernel selection): run them unmeasured.
        # Admission then learns from the shared kind, which is what the batches ahead of a waiting
        # request are.
        kinds = [True, False] if self.pipeline.exclusive_differs else [False]
        runs = [(1, k, False) for k in kinds]
        if self.pipeline.setup_per_batch_size:
            # Each larger batch's one-off setup (a graph capture) too, before any size is measured:
            # batch 2's time seeds the slope admission extrapolates every larger batch from.
            runs += [(b, False, False) for b in range(2, self.config.max_batch + 1)]
        runs += [(b, False, True) for b in measured]
        for batch, exclusive, observe in runs:
            noise = np.stack([noise_from_seed(k, config.num_action, config.action_dim) for k in range(batch)])
            batch_clouds = [clouds[i % len(clouds)] for i in range(batch)]
            start = self.clock()
            self.pipeline.run(batch_clouds, noise, exclusive=exclusive)
            if observe:
                self.times.observe_batch(batch, self.clock() - start)
        with self._cond:
            if self._state is State.STARTING:
                self._state = State.READY

    def stop_accepting(self) -> None:
        with self._cond:
            self._state = State.DRAINING

    def wait_idle(self, timeout: float) -> bool:
        """Block until every admitted request is answered; False if `timeout` passed first."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._pending:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
        return True

    def shutdown(self, timeout: float = 30.0) -> None:
        """Refuse new work, finish what was admitted, stop the worker."""
        self.stop_accepting()
        start = time.monotonic()
        self.wait_idle(timeout)
        self._prep.shutdown(wait=True, cancel_futures=False)
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._worker.join(max(0.0, timeout - (time.monotonic() - start)))

    def abandon(self) -> int:
        """Stop at once (a second stop signal): every admitted request not in the running batch is
        answered `overloaded` (another replica can take it), preparations not begun are dropped, and
        the worker stops after the batch it runs. Returns how many requests were answered so."""
        self.stop_accepting()
        with self._cond:
            dropped, self._waiting = self._waiting, []
            self._stopping = True
            self._cond.notify_all()
        self._prep.shutdown(wait=False, cancel_futures=True)
        message = "the server stopped before this request ran; send it again, to another replica if there is one"
        for job in dropped:
            job.fail(ErrorCode.OVERLOADED, message, STARTING_RETRY_MS)
        return len(dropped)

    @property
    def state(self) -> State:
        with self._cond:
            return self._state

    @property
    def pending(self) -> int:
        with self._cond:
            return self._pending

    @property
    def accepting(self) -> bool:
        return self.state is State.READY

    # ------------------------------------------------------------ admission
    def submit(self, envelope: RequestEnvelope, received: float) -> Future:
        """Future of an EngineResult, or ProtocolError raised at once (overloaded, bad_request).

        The future fails with ProtocolError too (bad_request for images that do not decode,
        empty_workspace, deadline_exceeded, internal).
        """
        self._check(envelope)
        arrival = self._arrival(envelope.request_id, received, envelope.deadline_ms)
        job = Job(envelope=envelope, received=received, due=arrival.due, future=Future())
        with self._cond:
            job.predicted = self._admit(arrival)
            job.admitted = self.clock()
            self._pending += 1
            self._waiting.append(job)
            self.metrics.queue_depth.set(self._pending)
        job.future.add_done_callback(self._release)
        self._prep.submit(self._prepare, job)
        return job.future

    def refusal(self, deadline_ms: float | None, received: float, request_id: str | None) -> ProtocolError | None:
        """The `overloaded` refusal a request with this budget would get on arrival now, or None.

        For a transport that learns the budget before the body (HTTP's hint headers): a body that
        would be refused is then neither read nor parsed. `submit` still admits the request itself.
        """
        arrival = self._arrival(request_id, received, deadline_ms)
        with self._cond:
            if self._state is State.READY and self._idle_admits(arrival):
                return None  # so `submit` will admit it: no need to predict its wait
            try:
                self._judge(arrival)
            except ProtocolError as refused:
                self._arrivals += 1  # it reached admission; `submit` counts the requests this lets through
                return refused
        return None

    def _arrival(self, request_id: str | None, received: float, deadline_ms: float | None) -> Arrival:
        """Its own deadline_ms is a request's budget, the server's --max-wait-ms when it has none."""
        budget_ms = deadline_ms if deadline_ms is not None else self.config.max_wait_ms
        return Arrival(request_id, received, received + budget_ms / 1e3, deadline_ms is not None)

    def _check(self, envelope: RequestEnvelope) -> None:
        config = self.pipeline.config
        noise = envelope.noise
        if noise is not None and noise.shape != (config.num_action, config.action_dim):
            raise ProtocolError(
                ErrorCode.BAD_REQUEST,
                f"noise must be float32 [{config.num_action}, {config.action_dim}] for this model, "
                f"got {list(noise.shape)}",
                envelope.request_id,
            )
        check_projection(envelope.width, envelope.height, envelope.intrinsics, self.pipeline.processing)

    def _admit(self, arrival: Arrival) -> float:
        """When `arrival` would be answered; ProtocolError(overloaded) unless by its due time. Holds the lock."""
        self._arrivals += 1
        predicted, idle = self._judge(arrival)
        if idle:
            self.metrics.idle_admissions.inc()
        return predicted

    def _judge(self, arrival: Arrival) -> tuple[float, bool]:
        """(when `arrival` would be answered, whether only because the engine is idle), or
        ProtocolError(overloaded), counted as a refusal. Holds the lock."""
        if self._state is not State.READY:
            reason = "starting: the model is loading" if self._state is State.STARTING else "shutting down"
            self._refuse(arrival, self._state.value, f"the server is {reason}; retry shortly or elsewhere",
                         STARTING_RETRY_MS)  # fmt: skip
        if self._pending >= self.config.queue_size:
            # a place frees when the running batch ends, or, with none running, after the next one
            now = self.clock()
            retry = self._free_at(now) - now if self._running else self.times.batch(1)
            self._refuse(
                arrival,
                "queue_full",
                f"{self._pending} requests are admitted (limit {self.config.queue_size}); retry later or add replicas",
                retry_after_ms(retry),
            )
        predicted = self._predict(arrival)
        wait, budget = predicted - arrival.received, arrival.budget
        if wait * (1 + WAIT_HEADROOM) <= budget:
            return predicted, False
        if self._idle_admits(arrival):
            return predicted, True
        whose = "its deadline_ms" if arrival.has_deadline else "the server's --max-wait-ms"
        self._refuse(
            arrival,
            "predicted_wait",
            f"the server would answer in about {wait * 1e3:.0f} ms, too close to or past {whose} "
            f"({budget * 1e3:.0f} ms); retry after the hinted delay or send to another replica",
            retry_after_ms(wait - budget / (1 + WAIT_HEADROOM)),  # when the queue will have drained enough
        )

    def _idle_admits(self, arrival: Arrival) -> bool:
        """An idle server admits what it could still answer in time on a good run: refusing would only
        leave it idle, and estimates learnt in a slow spell (or from the warm-up) would then never be
        re-measured, so that the server refused everything for good. Holds the lock."""
        return self._pending == 0 and self.times.fastest_answer() <= arrival.budget

    def _refuse(self, arrival: Arrival, reason: str, message: str, retry_after_ms: int) -> NoReturn:
        self.metrics.refusals.labels(reason).inc()
        raise ProtocolError(ErrorCode.OVERLOADED, message, arrival.request_id, retry_after_ms)

    def _predict(self, arrival: Arrival) -> float:
        """When `arrival` would be answered, were it admitted now. Holds the lock."""
        now = self.clock()
        preparing = [j for j in self._waiting if j.ready_at is None]
        # the arrival is last in line for a preparation thread (started None: not begun)
        started = [*(j.started for j in preparing), None]
        *expected, arrival_ready = ready_times(now, started, self.config.preprocess_threads, self.times.prepare())
        ready = {id(j): at for j, at in zip(preparing, expected, strict=True)}
        planned = [Planned(j.ready_at if j.ready_at is not None else ready[id(j)], j.due) for j in self._waiting]
        planned.append(Planned(arrival_ready, arrival.due))
        batch_s = self.times.table(self.config.max_batch)
        return finish_time(self._free_at(now), planned, batch_s, self.config.max_batch, len(planned) - 1)

    def _free_at(self, now: float) -> float:
        """When the worker will be free for the next batch. Holds the lock."""
        if not self._running:
            return now
        if self._worker_free < now:  # the running batch overran its plan: it is slow, not over
            return now + self.times.spread(self._running)
        return self._worker_free

    def _release(self, _: Future) -> None:
        with self._cond:
            self._pending -= 1
            self.metrics.queue_depth.set(self._pending)
            self._cond.notify_all()

    # ------------------------------------------------------------ preparation (decode + preprocess)
    def _prepare(self, job: Job) -> None:
        start = self.clock()
        with self._cond:
            job.started = start
        try:
            if job.expired(start):
                raise ProtocolError(ErrorCode.DEADLINE_EXCEEDED, expired_message(job), job.request_id)
            job.request = job.envelope.decode()
            decoded = self.clock()
            job.decode_ms = (job.admitted - job.received + decoded - start) * 1e3  # parsing counts too
            job.diagnostics = measure_input(job.request.frame, self.pipeline.processing)
            job.cloud = self.pipeline.prepare(job.request.frame)
            if SCENE in job.envelope.want:  # the very cloud the encoder gets, not a second preprocessing
                job.scene = encoder_scene(job.cloud, self.pipeline.processing, self.pipeline.config)
            job.preprocess_ms = (self.clock() - decoded) * 1e3
        except ProtocolError as err:
            self._drop(job, err.code, err.message)
            return
        except EmptyCloudError as exc:
            measured = job.diagnostics and add_model_counts(job.diagnostics, voxels=0, tokens=None)
            self._drop(job, ErrorCode.EMPTY_WORKSPACE, str(exc), measured)
            return
        except Exception:
            log.exception("request_id=%s preprocessing failed", job.request_id)
            self._drop(job, ErrorCode.INTERNAL, internal_message("preprocessing failed on the server", job.request_id))
            return
        self.times.observe_prepare(self.clock() - start)
        with self._cond:
            job.ready_at = self.clock()
            self._cond.notify_all()

    def _drop(self, job: Job, code: ErrorCode, message: str, diagnostics: Diagnostics | None = None) -> None:
        with self._cond:
            if job in self._waiting:
                self._waiting.remove(job)
        job.fail(code, message, diagnostics=diagnostics)

    # ------------------------------------------------------------ batching
    def _run_batches(self) -> None:
        lower_this_thread(self.config.compute_priority, self.config.compute_nice)
        while True:
            batch, expired = self._next_batch()
            for job in expired:  # answered outside the lock: replies go out from future callbacks
                job.fail(ErrorCode.DEADLINE_EXCEEDED, expired_message(job))
            if batch is None:
                return
            if batch:
                try:
                    self._infer(batch)
                except Exception:  # a fault around the model run: answer what is still open, keep serving
                    log.exception("batch of %d failed: %s", len(batch), [job.request_id for job in batch])
                    for job in batch:
                        job.fail(ErrorCode.INTERNAL, internal_message("inference failed on the server", job.request_id))
                finally:
                    with self._cond:
                        self._running = 0  # _worker_free counts only while a batch runs

    def _next_batch(self) -> tuple[list[Job] | None, list[Job]]:
        """The next batch to run (None: stop), and the requests found past their deadline."""
        window_end: float | None = None
        with self._cond:
            while True:
                ready = [j for j in self._waiting if j.ready_at is not None]
                if not ready:
                    if self._stopping and not self._waiting:
                        return None, []
                    self._cond.wait(0.5)
                    continue
                now = self.clock()
                expired = [j for j in ready if j.expired(now)]
                if expired:
                    self._waiting = [j for j in self._waiting if j not in expired]
                    return [], expired
                batch_s = self.times.table(self.config.max_batch)
                chosen = [ready[i] for i in take_batch(now, [Planned(now, j.due) for j in ready], batch_s,
                                                       self.config.max_batch)]  # fmt: skip
                window_end = window_end if window_end is not None else now + self.config.max_delay_ms / 1e3
                soon = self._joining_soon(chosen, now, window_end, batch_s)
                if soon is not None:  # woken early when a preparation ends
                    self._cond.wait(max(_MIN_WAIT_S, soon - now))
                    continue
                self._waiting = [j for j in self._waiting if j not in chosen]
                self._worker_free = now + batch_s[len(chosen)]
                self._running = len(chosen)
                return chosen, []

    def _joining_soon(self, chosen: list[Job], now: float, window_end: float, batch_s: list[float]) -> float | None:
        """When a request still being prepared should be ready to join `chosen`, if that is within
        the batch window and it would fit; None: run now. Holds the lock."""
        if len(chosen) >= self.config.max_batch or now >= window_end:
            return None
        prepare_s = self.times.prepare()
        due = min(j.due for j in chosen)
        for job in self._waiting:
            if job.ready_at is None and job.started is not None:
                expected = max(now, job.started + prepare_s)
                if expected <= window_end and expected + batch_s[len(chosen) + 1] <= min(due, job.due):
                    return min(expected, window_end)
        return None

    def _infer(self, batch: list[Job]) -> None:
        config = self.pipeline.config
        start = self.clock()
        noise = np.stack([self._noise(job, config.num_action, config.action_dim) for job in batch])
        self.metrics.batch_size.observe(len(batch))
        with self._cond:
            # Exclusive: nothing else waits, and no request came while the last batch ran (the robots
            # wait for their answers, or there is one), so none is likely to need a core while this
            # one runs. Where requests come during runs, even refused ones, a spinning worker would
            # slow their handling and the next frame's preprocessing, and the server's capacity.
            exclusive = not self._waiting and self._last_run_undisturbed
            arrivals = self._arrivals
        if exclusive:
            self.metrics.exclusive_batches.inc()
        try:
            out = self.pipeline.run([batched_cloud(job) for job in batch], noise, exclusive=exclusive)
        except Exception:
            log.exception("batch of %d failed: %s", len(batch), [job.request_id for job in batch])
            for job in batch:
                job.fail(ErrorCode.INTERNAL, internal_message("inference failed on the server", job.request_id))
            return
        end = self.clock()
        with self._cond:  # before the replies go out: a robot's next request comes after its answer
            self._last_run_undisturbed = self._arrivals == arrivals
            # and is judged with the worker free, not behind the rest of this batch's planned time
            self._running = 0
        # A faster exclusive run mixed into the shared estimate widens the deviation admission plans
        # with (overload goodput fell 1-10 % with --spin alone until these were kept apart)
        self.times.observe_batch(len(batch), end - start, exclusive=exclusive and self.pipeline.exclusive_differs)
        t = out.times
        model_ms = t.encoder + t.transformer + t.diffusion
        for job, chunk in zip(batch, out.chunks, strict=True):
            if end > job.due:
                self.metrics.late_answers.inc()
                log.debug("request_id=%s %s", job.request_id, lateness(job, start, end, len(batch)))
            if not np.isfinite(chunk.actions).all():
                log.error("request_id=%s the model produced non-finite actions", job.request_id)
                failure = (
                    "the model produced non-finite actions (a fault of the model or its runtime, not of the request)"
                )
                job.fail(ErrorCode.INTERNAL, internal_message(failure, job.request_id))
                continue
            ready_at = job.ready_at if job.ready_at is not None else start
            timings = ServerTimings(
                queue_wait=((job.started or job.admitted) - job.admitted + start - ready_at) * 1e3,
                decode=job.decode_ms,
                preprocess=job.preprocess_ms,
                encoder=t.encoder,
                transformer=t.transformer,
                diffusion=t.diffusion,
                # The batch's own work around the model stages (noise, the pipeline's output
                # conversion, these checks) and, for a later request of a batch, the earlier
                # replies (encoded and handed to their transport first): server time, not the
                # protocol's. The service adds the packing of this reply's actions.
                encode=max(0.0, (self.clock() - start) * 1e3 - model_ms),
                batch_size=len(batch),
            )
            voxels = len(batched_cloud(job))
            measured = job.diagnostics and add_model_counts(job.diagnostics, voxels, chunk.num_tokens, self.few_tokens)
            frame = job.request.frame if job.request is not None else None
            job.future.set_result(
                EngineResult(chunk=chunk, timings=timings, diagnostics=measured, frame=frame, scene=job.scene)
            )

    @staticmethod
    def _noise(job: Job, horizon: int, action_dim: int) -> np.ndarray:
        request = job.envelope
        if request.noise is not None:
            return request.noise
        if request.seed is not None:
            return noise_from_seed(request.seed, horizon, action_dim)
        return np.random.default_rng().standard_normal((horizon, action_dim)).astype(np.float32)
