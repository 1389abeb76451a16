"""The engine in-process with a fake pipeline: admission, predicted-wait refusal, deadlines,
batching, the batch window, draining, and what failures tell a client.

Service times are set by hand (a fresh ServiceTimes with chosen observations), so what
admission predicts follows from the test's numbers, not from this machine's speed; the fake
pipeline holds batches at a gate, so "while a batch runs" is a state the test controls.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import Future
from dataclasses import replace

import numpy as np
import pytest
from engine_fakes import FakePipeline, envelope, make_engine
from helpers import model_metadata
from malformed import leaks_internals

from rise_serve.protocol.frames import Intrinsics
from rise_serve.protocol.wire import ErrorCode, ProtocolError
from rise_serve.server.config import EngineConfig
from rise_serve.server.engine import Engine, EngineResult
from rise_serve.server.metrics import ServerMetrics
from rise_serve.server.service_times import ServiceTimes


def times(**batch_s: float) -> ServiceTimes:
    """Planned batch times exactly as given: b1=1.0 means a batch of 1 takes 1 s."""
    made = ServiceTimes()
    for name, seconds in batch_s.items():
        made.observe_batch(int(name[1:]), seconds)
    return made


def wait_until(condition, what: str, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.002)


def queued_and_prepared(engine: Engine) -> int:
    """Requests waiting for a batch whose preparation is over: what the next batch can take. Read
    under the engine's lock, so that a test waits for exactly this state rather than sleeping."""
    with engine._cond:
        return sum(job.ready_at is not None for job in engine._waiting)


def refusal(call) -> ProtocolError:
    with pytest.raises(ProtocolError) as caught:
        call()
    return caught.value


def failure(future: Future) -> ProtocolError:
    error = future.exception(10)
    assert isinstance(error, ProtocolError), error
    return error


@pytest.fixture
def pipeline():
    made = FakePipeline()
    yield made
    made.run_gate.open()
    made.prepare_gate.open()


@pytest.fixture
def engines():
    started: list[Engine] = []
    yield started
    for engine in started:
        engine.shutdown(5)


def running(pipeline: FakePipeline, count: int = 1) -> None:
    wait_until(lambda: pipeline.run_gate.waiting == count, f"{count} batch(es) held at the gate")


def test_a_lone_request_is_not_held_back_by_the_batch_window(pipeline, engines):
    engines.append(engine := make_engine(pipeline, max_delay_ms=10_000))
    result = engine.submit(envelope(1), time.monotonic()).result(5)  # a 10 s window would time this out
    assert isinstance(result, EngineResult) and result.timings.batch_size == 1
    assert pipeline.batches == [[1]]


class _SlowAroundItsStages(FakePipeline):
    """Reports 1 ms per model stage but spends at least OUTSIDE_S more in the run (output
    conversion, bookkeeping): work that no model stage counts."""

    OUTSIDE_S = 0.05

    def run(self, clouds, noise, exclusive=False):
        out = super().run(clouds, noise, exclusive)
        time.sleep(self.OUTSIDE_S)
        return replace(out, times=replace(out.times, encoder=1.0, transformer=1.0, diffusion=1.0))


def test_the_batchs_work_outside_the_model_stages_is_counted_in_encode(engines):
    """The stages add up to the server's time: what the run spends besides its model stages is
    server work (reported in `encode`), not time a client would blame on the protocol."""
    engines.append(engine := make_engine(_SlowAroundItsStages()))
    start = time.monotonic()
    timings = engine.submit(envelope(1), start).result(5).timings
    elapsed_ms = (time.monotonic() - start) * 1e3
    model_ms = timings.encoder + timings.transformer + timings.diffusion  # the 3 ms the run reported
    assert timings.encode >= _SlowAroundItsStages.OUTSIDE_S * 1e3 - model_ms
    assert timings.encode + model_ms <= elapsed_ms


def test_the_window_waits_for_a_request_about_to_be_ready(pipeline, engines):
    engines.append(engine := make_engine(pipeline, max_delay_ms=10_000, preprocess_threads=2))
    pipeline.prepare_gate.close()
    first, second = (engine.submit(envelope(tag), time.monotonic()) for tag in (1, 2))
    wait_until(lambda: pipeline.prepare_gate.waiting == 2, "both requests in preparation")
    pipeline.prepare_gate.open()
    assert first.result(10).timings.batch_size == 2 and second.result(10).timings.batch_size == 2
    assert pipeline.batches == [[1, 2]]


def test_predicted_wait_beyond_max_wait_is_refused_at_arrival_before_decoding(pipeline, engines):
    engines.append(engine := make_engine(pipeline, max_wait_ms=1500))
    engine.times = times(b1=1.0)
    pipeline.run_gate.close()
    before = time.monotonic()
    first = engine.submit(envelope(1), time.monotonic())  # predicted 1.0 s: admitted
    running(pipeline)
    # behind 1.0 s of running batch plus its own 1.0 s: refused, and never decoded (it would fail)
    refused = refusal(lambda: engine.submit(envelope(2, damaged=True), time.monotonic()))
    since_the_batch_began = time.monotonic() - before  # at most: the batch began after `before`
    assert refused.code is ErrorCode.OVERLOADED and "--max-wait-ms" in refused.message
    # until the 2 s predicted wait, with its 10 % headroom, fits the 1.5 s budget: 2 - 1.5 / 1.1 =
    # 0.636 s after the batch began, less the time since (whatever this machine's speed)
    latest = 2.0 - 1.5 / 1.1
    assert refused.retry_after_ms is not None
    assert max(1, math.floor((latest - since_the_batch_began) * 1e3)) <= refused.retry_after_ms <= 637
    # its own deadline_ms is its budget: one that allows 10 s is admitted behind the same batch
    patient = engine.submit(envelope(3, deadline_ms=10_000), time.monotonic())
    hurried = refusal(lambda: engine.submit(envelope(4, deadline_ms=100), time.monotonic()))
    assert hurried.code is ErrorCode.OVERLOADED and "deadline_ms" in hurried.message
    pipeline.run_gate.open()
    assert isinstance(first.result(10), EngineResult) and isinstance(patient.result(10), EngineResult)
    assert pipeline.batches == [[1], [3]], "refused requests never reached the pipeline"
    assert engine.metrics.refusals.labels("predicted_wait")._value.get() == 2
    # the same damaged request, admitted by an idle engine, is found out when decoded
    error = failure(engine.submit(envelope(5, damaged=True, deadline_ms=10_000), time.monotonic()))
    assert error.code is ErrorCode.BAD_REQUEST and error.message.startswith("depth: ")


def test_a_budget_known_before_the_body_is_judged_as_submit_would_judge_it(pipeline, engines):
    """`refusal` (HTTP's hint headers) gives the refusal `submit` would give, admits nothing."""
    engines.append(engine := make_engine(pipeline, max_wait_ms=1500))
    engine.times = times(b1=1.0)
    impossible = engine.refusal(100, time.monotonic(), "h-0")  # shorter than any answer, even idle
    assert impossible is not None and impossible.code is ErrorCode.OVERLOADED
    assert engine.refusal(1200, time.monotonic(), "h-0") is None, "an idle engine answers in 1.0 s"
    pipeline.run_gate.close()
    first = engine.submit(envelope(1), time.monotonic())
    running(pipeline)
    hurried = engine.refusal(1200, time.monotonic(), "h-1")  # behind the running batch: 2.0 s
    assert hurried is not None and hurried.code is ErrorCode.OVERLOADED and "deadline_ms" in hurried.message
    assert hurried.request_id == "h-1" and hurried.retry_after_ms and hurried.retry_after_ms >= 1
    submitted = refusal(lambda: engine.submit(envelope(2, deadline_ms=1200), time.monotonic()))
    assert submitted.code is ErrorCode.OVERLOADED and "deadline_ms (1200 ms)" in submitted.message
    assert "deadline_ms (1200 ms)" in hurried.message, "the same budget, judged the same way"
    no_deadline = engine.refusal(None, time.monotonic(), "h-2")  # the 1.5 s --max-wait-ms is its budget
    assert no_deadline is not None and "--max-wait-ms" in no_deadline.message
    assert engine.refusal(10_000, time.monotonic(), "h-3") is None, "a patient budget fits behind the batch"
    assert engine.pending == 1, "judging admits nothing"
    pipeline.run_gate.open()
    assert isinstance(first.result(10), EngineResult)
    assert engine.metrics.refusals.labels("predicted_wait")._value.get() == 4


def test_a_request_judged_by_its_hints_then_submitted_is_one_idle_admission(pipeline, engines):
    """HTTP judges a request by its headers, then submits its body: one request, counted once."""
    engines.append(engine := make_engine(pipeline, max_wait_ms=1500))
    engine.times = times(b1=0.5)
    for _ in range(30):  # a slow spell: predictions say ~10 s, past the budget; only idleness admits
        engine.times.observe_batch(1, 10.0)
    assert engine.refusal(1500, time.monotonic(), "h-1") is None
    assert isinstance(engine.submit(envelope(1, deadline_ms=1500), time.monotonic()).result(5), EngineResult)
    assert engine.metrics.idle_admissions._value.get() == 1
    assert engine.metrics.refusals.labels("predicted_wait")._value.get() == 0


def test_an_idle_engine_admits_despite_stale_estimates_and_relearns_them(pipeline, engines):
    engines.append(engine := make_engine(pipeline, max_wait_ms=1500))
    engine.times = times(b1=0.5)  # as warmed up
    for _ in range(30):  # then a slow spell: every prediction now says ~10 s, past the 1.5 s budget
        engine.times.observe_batch(1, 10.0)
    assert engine.times.batch(1) > 9
    answered = [engine.submit(envelope(tag), time.monotonic()).result(5) for tag in range(1, 41)]
    assert all(isinstance(r, EngineResult) for r in answered), "an idle engine never refuses for good"
    assert engine.metrics.idle_admissions._value.get() >= 1
    assert engine.times.batch(1) < 1.5, "the idle admissions re-measured the (instant) batch time"
    admitted_normally = engine.metrics.idle_admissions._value.get()
    engine.submit(envelope(41), time.monotonic()).result(5)
    assert engine.metrics.idle_admissions._value.get() == admitted_normally, "relearnt: predicted in time"
    # a busy engine keeps its promises: behind a held batch, a request predicted late is refused
    pipeline.run_gate.close()
    held = engine.submit(envelope(42), time.monotonic())
    running(pipeline)
    engine.times = times(b1=10.0)
    assert refusal(lambda: engine.submit(envelope(43), time.monotonic())).code is ErrorCode.OVERLOADED
    pipeline.run_gate.open()
    assert isinstance(held.result(10), EngineResult)
    # and an idle one refuses a budget shorter than the fastest answer it ever gave
    engine.times = times(b1=1.0)
    impossible = refusal(lambda: engine.submit(envelope(44, deadline_ms=500), time.monotonic()))
    assert impossible.code is ErrorCode.OVERLOADED and "deadline_ms" in impossible.message


def test_a_batch_running_past_its_plan_is_predicted_to_run_on_and_its_lateness_is_counted(pipeline, engines):
    engines.append(engine := make_engine(pipeline, max_wait_ms=60_000))
    engine.times = times(b1=0.2)
    engine.times.observe_batch(1, 1.2)  # mean 0.4 s, deviation 0.2 s: planned 0.4 + 2 x 0.2, spread 0.4
    planned, spread = engine.times.batch(1), engine.times.spread(1)
    assert spread > 0.1
    pipeline.run_gate.close()
    held = engine.submit(envelope(1, deadline_ms=planned * 1e3 + 100), time.monotonic())
    running(pipeline)
    time.sleep(planned + 0.15)  # the batch is now past the end admission planned for it, and past its due
    # were it over, the next would be answered after its own batch; since it runs on, that is too late
    budget_ms = (planned + spread / 2) * 1e3
    late = refusal(lambda: engine.submit(envelope(2, deadline_ms=budget_ms), time.monotonic()))
    assert late.code is ErrorCode.OVERLOADED and "deadline_ms" in late.message
    pipeline.run_gate.open()
    assert isinstance(held.result(10), EngineResult), "admitted work is answered, late or not"
    assert engine.metrics.late_answers._value.get() == 1, "answered after the promised time"
    on_time = engine.submit(envelope(3, deadline_ms=budget_ms), time.monotonic()).result(10)
    assert isinstance(on_time, EngineResult) and engine.metrics.late_answers._value.get() == 1


def test_a_full_queue_refuses_with_a_retry_hint(pipeline, engines):
    engines.append(engine := make_engine(pipeline, queue_size=2))
    pipeline.run_gate.close()
    admitted = [engine.submit(envelope(tag), time.monotonic()) for tag in (1, 2)]
    refused = refusal(lambda: engine.submit(envelope(3), time.monotonic()))
    assert refused.code is ErrorCode.OVERLOADED and "limit 2" in refused.message
    assert refused.retry_after_ms is not None and refused.retry_after_ms >= 1
    pipeline.run_gate.open()
    assert all(isinstance(f.result(10), EngineResult) for f in admitted)
    assert engine.metrics.refusals.labels("queue_full")._value.get() == 1


def test_a_full_queue_with_no_batch_running_hints_the_next_batchs_time(pipeline, engines):
    # both admitted requests are still being prepared: a place frees once the next batch has run (1 s)
    engines.append(engine := make_engine(pipeline, queue_size=2, preprocess_threads=2))
    engine.times = times(b1=1.0)
    pipeline.prepare_gate.close()
    admitted = [engine.submit(envelope(tag), time.monotonic()) for tag in (1, 2)]
    refused = refusal(lambda: engine.submit(envelope(3), time.monotonic()))
    assert refused.code is ErrorCode.OVERLOADED and "limit 2" in refused.message
    assert refused.retry_after_ms is not None and 1000 <= refused.retry_after_ms <= 2000
    pipeline.prepare_gate.open()
    assert all(isinstance(f.result(10), EngineResult) for f in admitted)


def test_a_batch_that_ended_early_frees_the_worker_for_admission(pipeline, engines):
    # planned at 1 s, the first batch is over at once; what comes next is judged from now, not from 1 s on
    engines.append(engine := make_engine(pipeline, max_batch=1, max_wait_ms=2500, preprocess_threads=2))
    engine.times = times(b1=1.0)
    assert isinstance(engine.submit(envelope(1), time.monotonic()).result(10), EngineResult)
    engine.times = times(b1=1.0)  # forget the fake's instant run: admission plans with 1 s batches
    pipeline.prepare_gate.close()
    waiting = engine.submit(envelope(2), time.monotonic())  # not idle from here on: no idle admission
    wait_until(lambda: pipeline.prepare_gate.waiting == 1, "request 2 in preparation")
    # two 1 s batches from now: 2.0 s x 1.1 headroom fits 2.5 s; from the first batch's planned end it would not
    behind = engine.submit(envelope(3), time.monotonic())
    pipeline.prepare_gate.open()
    assert isinstance(waiting.result(10), EngineResult) and isinstance(behind.result(10), EngineResult)


def test_a_request_sent_on_an_answer_is_judged_with_the_worker_free(pipeline, engines):
    # a robot sends its next frame the moment its answer comes: the batch that answered it is over,
    # though the worker has not yet left it; behind its planned end (1 s on) the 1.5 s budget fails
    engines.append(engine := make_engine(pipeline, max_batch=2, max_wait_ms=1500, preprocess_threads=2))
    engine.times = times(b1=1.0, b2=1.0)
    judged: dict[str, object] = {}

    def on_answer(_: Future) -> None:
        pipeline.prepare_gate.close()
        judged["other"] = engine.submit(envelope(2), time.monotonic())  # another robot's, still preparing
        try:
            judged["next"] = engine.submit(envelope(3), time.monotonic())
        except ProtocolError as refused:
            judged["next"] = refused

    pipeline.run_gate.close()
    first = engine.submit(envelope(1), time.monotonic())
    first.add_done_callback(on_answer)  # before the answer: it runs on the engine's worker, as a reply does
    running(pipeline)
    pipeline.run_gate.open()
    wait_until(lambda: "next" in judged, "the next request judged")
    assert isinstance(judged["next"], Future), judged["next"]
    pipeline.prepare_gate.open()
    assert isinstance(judged["next"].result(10), EngineResult)


class _FailsAfterTheRun(FakePipeline):
    """The model runs, then the batch's bookkeeping fails (a bug after the pipeline returned)."""

    drop_a_chunk = False

    def run(self, clouds, noise, exclusive=False):
        out = super().run(clouds, noise, exclusive)
        return replace(out, chunks=out.chunks[:-1]) if self.drop_a_chunk else out


def test_a_fault_after_the_model_ran_answers_internal_and_the_engine_keeps_serving(engines, caplog):
    pipeline = _FailsAfterTheRun()
    engines.append(engine := make_engine(pipeline))
    pipeline.drop_a_chunk = True  # one chunk too few: the reply loop fails on it
    with caplog.at_level(logging.ERROR, logger="rise_serve.server.engine"):
        error = failure(engine.submit(envelope(1), time.monotonic()))
    assert error.code is ErrorCode.INTERNAL and "request_id=req-1" in error.message
    assert any("batch of 1 failed" in r.getMessage() for r in caplog.records)
    pipeline.drop_a_chunk = False
    assert isinstance(engine.submit(envelope(2), time.monotonic()).result(10), EngineResult), "the worker lives"


def test_waiting_requests_run_together_when_their_promises_allow(pipeline, engines):
    engines.append(engine := make_engine(pipeline, max_batch=8))
    engine.times = times(b1=1, b2=0.002)
    pipeline.run_gate.close()
    first = engine.submit(envelope(1), time.monotonic())
    running(pipeline)
    rest = [engine.submit(envelope(tag), time.monotonic()) for tag in (2, 3, 4, 5)]
    wait_until(lambda: queued_and_prepared(engine) == 4, "all four prepared and queued")
    pipeline.run_gate.open()
    assert first.result(10).timings.batch_size == 1
    assert [f.result(10).timings.batch_size for f in rest] == [4, 4, 4, 4]
    assert pipeline.batches == [[1], [2, 3, 4, 5]]


def test_a_batch_runs_exclusive_only_with_nothing_behind_it_after_a_run_no_request_came_during(pipeline, engines):
    """An exclusive batch may keep the CPU's threads busy-waiting (the pipeline's choice). Where requests
    come while batches run, even ones refused, the cores are left to their handling instead."""
    engines.append(engine := make_engine(pipeline, max_batch=1))

    def submit(tag: int) -> Future:
        return engine.submit(envelope(tag), time.monotonic())

    submit(1).result(5)
    pipeline.run_gate.close()
    second = submit(2)
    running(pipeline)
    behind = [submit(3), submit(4)]  # they come while 2 runs
    pipeline.run_gate.open()
    assert all(isinstance(f.result(10), EngineResult) for f in [second, *behind])
    submit(5).result(5)
    pipeline.run_gate.close()
    sixth = submit(6)
    running(pipeline)
    assert engine.refusal(0.001, time.monotonic(), "req-refused") is not None  # comes while 6 runs
    pipeline.run_gate.open()
    assert isinstance(sixth.result(10), EngineResult)
    submit(7).result(5)
    submit(8).result(5)
    assert pipeline.batches == [[1], [2], [3], [4], [5], [6], [7], [8]]
    # 3 ran with 4 behind it; 7 after the run that a refused request came during; the others alone
    # after runs that no request came during (4: none came while 3 ran)
    assert pipeline.exclusive == [True, True, False, True, True, True, False, True]
    assert engine.metrics.exclusive_batches._value.get() == 6  # rise_exclusive_batches_total


@pytest.mark.parametrize("differs", [True, False])
def test_warm_up_pays_the_first_run_of_each_kind_and_learns_from_the_shared_one(pipeline, engines, differs):
    pipeline.exclusive_differs = differs
    engines.append(engine := make_engine(pipeline, warm=False, max_batch=1))
    engine.warm_up([np.zeros((4, 6), np.float32)] * 2)
    # unmeasured: an exclusive run only where it is a different run; then batch 1 measured, shared
    assert pipeline.exclusive == ([True] if differs else []) + [False, False]


@pytest.mark.parametrize("per_size", [True, False])
def test_warm_up_runs_every_batch_size_where_each_has_its_own_setup(pipeline, engines, per_size):
    pipeline.setup_per_batch_size = per_size  # CUDA graphs: captured on each size's first run
    engines.append(engine := make_engine(pipeline, warm=False, max_batch=4))
    engine.warm_up([np.zeros((4, 6), np.float32)] * 2)
    assert [len(b) for b in pipeline.batches] == ([1, 2, 3, 4, 1, 2] if per_size else [1, 1, 2])
    assert engine.accepting, "ready once warmed up"


class SetupPerSizePipeline(FakePipeline):
    """Each batch size's first run pays a 5 s setup (a CUDA graph capture), on a fake clock."""

    setup_per_batch_size = True

    def __init__(self) -> None:
        super().__init__()
        self.now = 0.0
        self.sizes_run: set[int] = set()

    def run(self, clouds, noise, exclusive=False):
        self.now += 0.01 * len(clouds) + (0.0 if len(clouds) in self.sizes_run else 5.0)
        self.sizes_run.add(len(clouds))
        return super().run(clouds, noise, exclusive)


def test_warm_up_measures_no_batch_size_on_its_setup_run(engines):
    """Batch 2's time seeds the slope larger batches are planned from: measured on its capture
    run, every batch would look seconds long and admission would stop batching."""
    pipeline = SetupPerSizePipeline()
    config = EngineConfig(max_wait_ms=600_000.0, max_batch=4)
    engines.append(engine := Engine(pipeline, config, ServerMetrics.create(4), clock=lambda: pipeline.now))
    engine.start()
    engine.warm_up([np.zeros((4, 6), np.float32)] * 2)
    assert engine.times.batch(1) == pytest.approx(0.01, abs=0.005)
    assert engine.times.batch(2) == pytest.approx(0.02, abs=0.01)
    assert engine.times.batch(4) < 0.1


@pytest.mark.parametrize("differs", [True, False])
def test_an_exclusive_run_is_learnt_apart_only_where_the_pipeline_runs_it_faster(pipeline, engines, differs):
    # mixed into the shared estimate, faster exclusive runs widen the deviation admission plans with;
    # where they are ordinary runs they must still re-measure it (an idle server relearns stale times)
    pipeline.exclusive_differs = differs
    engines.append(engine := make_engine(pipeline))
    engine.times = times(b1=0.5)
    engine.submit(envelope(1), time.monotonic()).result(5)  # alone: an exclusive batch, instant here
    assert pipeline.exclusive == [True]
    assert (engine.times.batch(1) == 0.5) is differs
    assert engine.times.fastest_answer() < 0.5


def test_a_batch_does_not_grow_past_a_members_deadline(pipeline, engines):
    engines.append(engine := make_engine(pipeline, max_batch=8))
    engine.times = times(b1=0.5, b2=5.0)  # a second member would take the batch to 5 s
    pipeline.run_gate.close()
    first = engine.submit(envelope(1), time.monotonic())
    running(pipeline)
    tight = engine.submit(envelope(2, deadline_ms=3000), time.monotonic())
    loose = engine.submit(envelope(3), time.monotonic())
    wait_until(lambda: queued_and_prepared(engine) == 2, "both prepared and queued")
    pipeline.run_gate.open()
    for future in (first, tight, loose):
        assert isinstance(future.result(10), EngineResult)
    assert pipeline.batches == [[1], [2], [3]], "the 3 s deadline kept the 5 s batch from forming"


def test_deadline_passed_while_queued_is_answered_not_computed(pipeline, engines):
    engines.append(engine := make_engine(pipeline))
    engine.times = times(b1=0.001)
    pipeline.run_gate.close()
    first = engine.submit(envelope(1), time.monotonic())
    running(pipeline)
    late = engine.submit(envelope(2, deadline_ms=200), time.monotonic())  # predicted 2 ms: admitted
    time.sleep(0.3)  # past its deadline while the first batch is held
    pipeline.run_gate.open()
    assert isinstance(first.result(10), EngineResult)
    error = failure(late)
    assert error.code is ErrorCode.DEADLINE_EXCEEDED and error.request_id == "req-2"
    assert pipeline.batches == [[1]]


def test_before_warm_up_requests_are_refused_as_starting(pipeline, engines):
    engines.append(engine := make_engine(pipeline, warm=False))
    refused = refusal(lambda: engine.submit(envelope(1), time.monotonic()))
    assert refused.code is ErrorCode.OVERLOADED and "starting" in refused.message
    assert refused.retry_after_ms is not None


def test_draining_refuses_new_requests_and_finishes_admitted_ones(pipeline, engines):
    engines.append(engine := make_engine(pipeline))
    pipeline.run_gate.close()
    admitted = engine.submit(envelope(1), time.monotonic())
    running(pipeline)
    engine.stop_accepting()
    refused = refusal(lambda: engine.submit(envelope(2), time.monotonic()))
    assert refused.code is ErrorCode.OVERLOADED and "shutting down" in refused.message
    assert refused.retry_after_ms is not None
    assert not engine.wait_idle(0.05), "the admitted request is still running"
    pipeline.run_gate.open()
    assert isinstance(admitted.result(10), EngineResult)
    assert engine.wait_idle(5) and engine.pending == 0


def test_a_failing_pipeline_answers_internal_without_its_message(pipeline, engines, caplog):
    engines.append(engine := make_engine(pipeline))
    pipeline.fail_run = True
    with caplog.at_level(logging.ERROR):
        error = failure(engine.submit(envelope(7), time.monotonic()))
    assert error.code is ErrorCode.INTERNAL and "request_id=req-7" in error.message
    assert leaks_internals(error.message) == [] and "Open3D" not in error.message
    assert "Open3D" in caplog.text, "the details stay in the server log"


def test_an_empty_workspace_is_the_clients_error(pipeline, engines):
    engines.append(engine := make_engine(pipeline))
    pipeline.empty = True
    assert failure(engine.submit(envelope(1), time.monotonic())).code is ErrorCode.EMPTY_WORKSPACE


@pytest.mark.parametrize(
    "intrinsics", [{"fx": 1e-6}, {"cy": 1e11}, {"fy": 1e-9, "cx": 1e300}, {"fx": 1e-3, "fy": 1e-3}]
)
def test_absurd_intrinsics_are_refused_before_preprocessing(pipeline, engines, intrinsics):
    engines.append(engine := make_engine(pipeline))
    good = envelope(1)
    bad = replace(good, intrinsics=Intrinsics(**{**vars(good.intrinsics), **intrinsics}))
    refused = refusal(lambda: engine.submit(bad, time.monotonic()))
    assert refused.code is ErrorCode.BAD_REQUEST and "intrinsics" in refused.message
    assert pipeline.batches == []


def test_noise_of_the_wrong_shape_is_refused(pipeline, engines):
    engines.append(engine := make_engine(pipeline))
    bad = replace(envelope(1), noise=np.zeros((3, 10), np.float32))
    assert refusal(lambda: engine.submit(bad, time.monotonic())).code is ErrorCode.BAD_REQUEST


class _BrokenRobotLog:
    """A robot log whose bookkeeping fails: a server bug while a reply is being made."""

    def record(self, *args, **kwargs) -> None:
        raise KeyError("robot table corrupted")


def test_a_fault_while_replying_still_answers_internal(pipeline, engines, caplog):
    from rise_serve.protocol.wire import decode_reply, encode_request
    from rise_serve.server.metrics import ServerMetrics
    from rise_serve.server.service import InferenceService

    engines.append(engine := make_engine(pipeline))
    service = InferenceService(ServerMetrics.create(8), robots=_BrokenRobotLog())  # type: ignore[arg-type]
    service.attach(engine, model_metadata())
    request = encode_request(envelope(1).decode())
    with caplog.at_level(logging.ERROR, logger="rise_serve.server.service"):
        outcome = service.infer(request, None, "http").result(10)  # before: never completed, a hung reply
    reply = decode_reply(outcome.body)
    assert outcome.error is ErrorCode.INTERNAL and reply.code is ErrorCode.INTERNAL
    assert "request_id=req-1" in reply.message and "robot table" not in reply.message
    assert any("replying failed" in r.getMessage() and r.exc_info for r in caplog.records)


def test_abandoning_answers_what_has_not_run_and_lets_the_running_batch_finish(pipeline, engines):
    # a second stop signal: the batch that runs finishes; every other admitted request is told at
    # once to go elsewhere instead of being computed before the process may exit
    engines.append(engine := make_engine(pipeline, max_batch=1))
    pipeline.run_gate.close()
    first = engine.submit(envelope(1), time.monotonic())
    running(pipeline)
    queued = [engine.submit(envelope(tag), time.monotonic()) for tag in (2, 3, 4)]
    assert engine.abandon() == 3
    for future in queued:
        error = failure(future)
        assert error.code is ErrorCode.OVERLOADED and error.retry_after_ms and "another replica" in error.message
    pipeline.run_gate.open()
    assert isinstance(first.result(10), EngineResult)
    assert pipeline.batches == [[1]], "nothing after the running batch was computed"
    assert refusal(lambda: engine.submit(envelope(5), time.monotonic())).code is ErrorCode.OVERLOADED


def test_a_refusal_after_parsing_is_logged_with_its_robot(pipeline, engines, caplog):
    from rise_serve.protocol.wire import encode_request
    from rise_serve.server.metrics import ServerMetrics
    from rise_serve.server.service import InferenceService

    engines.append(engine := make_engine(pipeline))
    service = InferenceService(ServerMetrics.create(8))
    service.attach(engine, model_metadata())
    wrong_noise = replace(envelope(1).decode(), noise=np.zeros((3, 10), np.float32))
    with caplog.at_level(logging.INFO, logger="rise_serve.server.service"):
        outcome = service.infer(encode_request(wrong_noise), None, "zenoh").result(10)
    assert outcome.error is ErrorCode.BAD_REQUEST
    assert any("request_id=req-1 robot=robot bad_request" in r.getMessage() for r in caplog.records), caplog.text
