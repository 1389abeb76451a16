"""The batch planner and the service-time estimates, as pure functions with hand-worked numbers."""

from __future__ import annotations

import math

import pytest

from rise_serve.server.planner import Planned, finish_time, ready_times, take_batch
from rise_serve.server.service_times import DEVIATIONS, WEIGHT, ServiceTimes

LINEAR = [0.0, 1.0, 2.0, 3.0, 4.0]  # a batch of b takes b seconds


def test_a_batch_takes_what_every_members_due_time_allows():
    ready = [Planned(0, 10), Planned(0, 10), Planned(0, 2.5), Planned(0, 10)]
    # at t=0: 1 member ends at 1, 2 at 2, 3 at 3 > the third's 2.5: it is skipped, the fourth joins
    assert take_batch(0.0, ready, LINEAR, max_batch=4) == [0, 1, 3]
    assert take_batch(0.0, ready, LINEAR, max_batch=2) == [0, 1]
    assert take_batch(0.0, [Planned(0, -1)], LINEAR, 4) == [0], "the first always runs"
    assert take_batch(0.0, [], LINEAR, 4) == []


def test_requests_already_late_batch_together_instead_of_one_by_one():
    # a run slower than planned made the first three late even alone (due before 0 + 1): they
    # cannot be helped, and batches of one would make everyone after them late too
    late = [Planned(0, 0.5)] * 3
    assert take_batch(0.0, late, LINEAR, max_batch=4) == [0, 1, 2]
    # a member still in time binds the batch as before: a batch of 3 ends at 3, after its 2.5
    mixed = [Planned(0, 0.5), Planned(0, 2.5), Planned(0, 0.5), Planned(0, 10)]
    assert take_batch(0.0, mixed, LINEAR, max_batch=4) == [0, 1]
    assert take_batch(0.0, [Planned(0, 0.5), Planned(0, 10), Planned(0, 0.5)], LINEAR, 4) == [0, 1, 2]


def test_finish_time_follows_the_batches_that_would_form():
    waiting = [Planned(0, 100)] * 3 + [Planned(0, 100)]
    # worker busy until 1; batches of at most 2: [0, 1] end at 3, [2, 3] at 5
    assert finish_time(1.0, waiting, LINEAR, 2, target=1) == 3.0
    assert finish_time(1.0, waiting, LINEAR, 2, target=3) == 5.0
    # a request not ready until 4 waits for itself, alone: 4 + 1
    late = [Planned(0, 100), Planned(4.0, 100)]
    assert finish_time(0.0, late, LINEAR, 4, target=1) == 5.0
    assert finish_time(0.0, late, LINEAR, 4, target=7) == math.inf


def test_ready_times_model_a_fifo_pool():
    # one thread: a preparation that began at 0 ends at 2; the next two follow it
    assert ready_times(1.0, [0.0, None, None], threads=1, prepare_s=2.0) == [2.0, 4.0, 6.0]
    # two threads: both waiting ones start at once
    assert ready_times(1.0, [None, None], threads=2, prepare_s=2.0) == [3.0, 3.0]
    # overdue preparation: expected now, not in the past
    assert ready_times(5.0, [0.0], threads=1, prepare_s=2.0) == [5.0]


def test_service_times_interpolate_and_extrapolate():
    times = ServiceTimes()
    assert times.batch(3) == 0.0 and not times.known
    times.observe_batch(1, 1.0)
    assert times.batch(1) == 1.0 and times.batch(4) == 4.0, "one size known: proportional beyond it"
    times.observe_batch(3, 2.0)
    assert times.batch(2) == pytest.approx(1.5)
    assert times.batch(5) == pytest.approx(3.0), "the slope of the two largest continues"
    assert times.table(3) == pytest.approx([0.0, 1.0, 1.5, 2.0])


def test_estimates_plan_for_the_slow_runs():
    times = ServiceTimes()
    times.observe_batch(1, 1.0)
    times.observe_batch(1, 2.0)
    mean = 1.0 + WEIGHT * 1.0
    deviation = WEIGHT * 1.0
    assert times.batch(1) == pytest.approx(mean + DEVIATIONS * deviation)
    assert times.spread(1) == pytest.approx(DEVIATIONS * deviation)
    times.observe_prepare(0.1)
    assert times.prepare() == pytest.approx(0.1)


def test_exclusive_runs_leave_the_plan_alone_but_count_as_the_fastest_answer():
    # a run the pipeline made faster (busy-waiting workers) says nothing about the shared batches
    # that admission plans the requests ahead with, but an idle server could answer that fast
    times = ServiceTimes()
    times.observe_batch(1, 1.0)
    times.observe_batch(1, 2.0)
    planned, spread = times.batch(1), times.spread(1)
    times.observe_prepare(0.1)
    for _ in range(5):
        times.observe_batch(1, 0.4, exclusive=True)
    assert (times.batch(1), times.spread(1)) == (planned, spread)
    assert times.fastest_answer() == pytest.approx(0.1 + 0.4)
