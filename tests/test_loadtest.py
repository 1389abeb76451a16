"""rise-load: open-loop schedules, percentile maths, report consistency, and real runs on loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
from helpers import ServerProcess, free_port, metric

from rise_serve.client.loadtest.cli import main as rise_load
from rise_serve.client.loadtest.config import LoadConfig
from rise_serve.client.loadtest.payloads import PayloadTemplate
from rise_serve.client.loadtest.report import STAGES, check_slo, summarise
from rise_serve.client.loadtest.runner import LoadRun, RunPlan, settle
from rise_serve.client.loadtest.samples import OK, TIMEOUT, TRANSPORT, Sample, stopped_answering
from rise_serve.client.loadtest.schedule import make_schedules, merged
from rise_serve.client.loadtest.stats import Distribution, percentile
from rise_serve.protocol.frames import RGBD
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import TransportError
from rise_serve.protocol.wire import (
    ActionChunk,
    ErrorCode,
    ErrorReply,
    InferReply,
    ProtocolError,
    ServerTimings,
    decode_reply,
    decode_request,
    encode_error,
    encode_reply,
)

TOKEN = "load-token"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def small_frame(frames_dir) -> RGBD:
    frame = RecordedFrames(frames_dir).frame(0)
    return RGBD(frame.color[:90, :160].copy(), frame.depth[:90, :160].copy(), frame.intrinsics, 0.001, 7.5)


# ---------------------------------------------------------------- schedule


def test_schedules_are_fixed_periodic_and_phased():
    schedules = make_schedules(robots=4, hz=10, seed=3)
    assert make_schedules(robots=4, hz=10, seed=3) == schedules, "the seed makes the phases repeatable"
    assert len({s.phase_s for s in schedules}) == 4, "robots do not fire in lockstep"
    for s in schedules:
        assert 0 <= s.phase_s < 0.1
        assert [s.intended(k) for k in range(3)] == pytest.approx([s.phase_s + k * 0.1 for k in range(3)])
    due = list(merged(schedules, until=1.0))
    assert [d.time for d in due] == sorted(d.time for d in due), "merged in time order"
    for s in schedules:
        mine = [d for d in due if d.robot == s.robot]
        assert [d.seq for d in mine] == list(range(s.count_before(1.0))) and len(mine) == 10


class BlockingTransport:
    """Answers only once released: the schedule must not wait for it."""

    def __init__(self, release: threading.Event, body: bytes):
        self.release, self.body, self.calls = release, body, 0
        self._lock = threading.Lock()

    def infer(self, payload: bytes, timeout: float, hints: object = None) -> bytes:
        with self._lock:
            self.calls += 1
        self.release.wait(timeout)
        return self.body

    def metadata(self, timeout: float) -> bytes:
        raise NotImplementedError

    def close(self) -> None:
        pass


def chunk_reply(batch_size: int = 1) -> bytes:
    chunk = ActionChunk("r", "model", np.zeros((20, 10), np.float32), tuple(f"a{i}" for i in range(10)))
    timings = ServerTimings(
        queue_wait=3.0, decode=1.0, preprocess=2.0, encoder=4.0, diffusion=5.0, batch_size=batch_size
    )
    return encode_reply(InferReply(chunk, timings, server_receive_time=100.0, server_send_time=100.015))


def test_open_loop_sends_on_schedule_while_no_reply_has_come(small_frame):
    release = threading.Event()
    plan = RunPlan(robots=2, hz=20, duration_s=0.5, warmup_s=0.0, timeout_s=60)
    transports = [BlockingTransport(release, chunk_reply()) for _ in range(2)]
    run = LoadRun(plan, [PayloadTemplate(small_frame)], transports)
    expected = sum(s.count_before(plan.total_s) for s in run.schedules)
    run.start()
    deadline = time.monotonic() + 30  # a sanity bound, not a timing requirement
    while run.snapshot().sent < expected and time.monotonic() < deadline:
        time.sleep(0.01)
    blocked = run.snapshot()
    assert blocked.sent == expected and blocked.ok == 0, "every request went out though none was answered"
    release.set()
    samples = run.wait()
    assert sum(t.calls for t in transports) == expected == len(samples) == 20
    assert all(s.outcome == OK for s in samples)
    for s in samples:
        assert s.intended == pytest.approx(run.schedules[s.robot].intended(s.seq)), "intended times come from the plan"
        assert s.sent >= s.intended and s.latency_ms >= s.service_ms


def test_a_send_handed_over_before_its_time_waits_for_it_and_a_stop_meanwhile_cancels_it(small_frame):
    # The run's clock stands still: every send is handed to its thread SEND_LEAD_S early (real
    # time) and then waits for an intended time that never comes, until the run is stopped.
    release = threading.Event()
    release.set()
    plan = RunPlan(robots=2, hz=50, duration_s=1.0, timeout_s=5)
    transports = [BlockingTransport(release, chunk_reply()) for _ in range(2)]
    run = LoadRun(plan, [PayloadTemplate(small_frame)], transports, clock=lambda: 100.0)
    run.start()
    deadline = time.monotonic() + 30  # a sanity bound, not a timing requirement
    while run.snapshot().sent < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert run.snapshot().sent >= 2, "sends are handed over before they are due"
    run.stop()
    assert run.wait() == [] and sum(t.calls for t in transports) == 0, "nothing left before its time"
    assert run.snapshot().sent == 0 and run.snapshot().in_flight == 0, "and the cancelled sends are not counted"


class BrokenTransport(BlockingTransport):
    """A transport with a bug: every call raises something no send expects."""

    def infer(self, payload: bytes, timeout: float, hints: object = None) -> bytes:
        raise RuntimeError("a bug in a transport")


def test_a_send_that_fails_on_a_bug_ends_the_run_and_is_raised(small_frame):
    plan = RunPlan(robots=1, hz=20, duration_s=0.2, warmup_s=0.0, timeout_s=5)
    run = LoadRun(plan, [PayloadTemplate(small_frame)], [BrokenTransport(threading.Event(), b"")])
    run.start()
    deadline = time.monotonic() + 30  # a sanity bound: before, running() stayed true for good
    while run.running() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not run.running(), "the run waited for outcomes that a failed send never counts"
    with pytest.raises(RuntimeError, match="a bug in a transport"):
        run.wait()


def test_a_chunk_reply_with_a_malformed_timestamp_is_a_bad_reply():
    message = msgpack.unpackb(chunk_reply())
    message["server_receive_time"] = "n/a"
    with pytest.raises(ProtocolError, match="malformed chunk reply"):
        decode_reply(msgpack.packb(message, use_bin_type=True))


class ScriptedTransport:
    """Answers with the given bodies in turn."""

    def __init__(self, bodies: list[bytes]):
        self.bodies, self.calls = list(bodies), 0

    def infer(self, payload: bytes, timeout: float, hints: object = None) -> bytes:
        self.calls += 1
        return self.bodies.pop(0)

    def close(self) -> None:
        pass


def test_settle_waits_until_the_server_takes_work_again(small_frame):
    overloaded = encode_error(ErrorReply(ErrorCode.OVERLOADED, "queue full"))
    transport = ScriptedTransport([overloaded, overloaded, chunk_reply()])
    assert settle(transport, PayloadTemplate(small_frame), timeout_s=60) == 3 == transport.calls


class RefusingTransport:
    """A server that has gone: every request fails to connect at once."""

    def __init__(self) -> None:
        self.calls = 0

    def infer(self, payload: bytes, timeout: float, hints: object = None) -> bytes:
        self.calls += 1
        raise TransportError("connection refused")

    def close(self) -> None:
        pass


def test_settle_gives_up_at_once_on_a_server_that_is_not_there(small_frame):
    transport = RefusingTransport()
    started = time.monotonic()
    with pytest.raises(TransportError, match=r"not answering \(connection refused\)"):
        settle(transport, PayloadTemplate(small_frame), timeout_s=300)
    assert transport.calls == 3 and time.monotonic() - started < 60  # not the 300 s a backlog may take


def _samples(outcomes: list[str], every_s: float = 0.1) -> list[Sample]:
    return [Sample(robot=0, seq=i, intended=i * every_s, sent=i * every_s, done=i * every_s, outcome=o)
            for i, o in enumerate(outcomes)]  # fmt: skip


def test_a_run_whose_last_second_failed_to_connect_says_when_the_server_stopped():
    assert stopped_answering(_samples([OK] * 20 + [TRANSPORT] * 15)) == pytest.approx(2.0)
    assert stopped_answering(_samples([OK] * 20 + [TRANSPORT] * 5)) is None, "half a second: a blip"
    assert stopped_answering(_samples([TRANSPORT] * 15 + [OK])) is None, "it answered again"
    assert stopped_answering(_samples([OK] * 5 + ["overloaded"] * 20)) is None, "refusals are answers"


def test_latency_counts_a_late_send():
    s = Sample(robot=0, seq=0, intended=1.0, sent=1.2, done=1.5, outcome=OK)
    assert s.latency_ms == pytest.approx(500) and s.service_ms == pytest.approx(300)
    assert s.send_lag_ms == pytest.approx(200)


# ---------------------------------------------------------------- statistics


def test_nearest_rank_percentiles():
    values = [float(v) for v in range(1, 101)]
    assert [percentile(values, q) for q in (0, 50, 90, 99, 100)] == [1, 50, 90, 99, 100]
    assert percentile([4.0], 99) == 4.0
    assert percentile([1.0, 2.0], 50) == 1.0, "nearest rank reports a real sample, never an interpolation"
    rng = np.random.default_rng(0)
    for n in (3, 17, 1000):
        data = sorted(rng.exponential(100, n).tolist())
        for q in (50, 90, 99):
            assert percentile(data, q) == np.percentile(data, q, method="inverted_cdf")
    with pytest.raises(ValueError):
        percentile([], 50)
    assert Distribution.of([]) is None
    d = Distribution.of([5.0, 1.0, 3.0])
    assert (d.count, d.mean, d.p50, d.max) == (3, 3.0, 3.0, 5.0)


# ---------------------------------------------------------------- report


def sample(robot, seq, intended, latency_ms, outcome=OK, warmup=False, batch=1):
    done = intended + latency_ms / 1e3
    timings = ServerTimings(encoder=10.0 * (seq + 1), batch_size=batch) if outcome == OK else None
    server_ms = latency_ms / 2 if outcome == OK else None
    retry = 250 if outcome == ErrorCode.OVERLOADED.value else None
    return Sample(robot, seq, intended, intended, done, outcome, timings, server_ms, warmup, retry)


def test_report_counts_are_consistent():
    plan = RunPlan(robots=2, hz=2, duration_s=2.0, warmup_s=1.0)
    samples = [
        sample(0, 0, 0.1, 900, warmup=True),  # warm-up: not counted
        sample(0, 1, 1.1, 100),
        sample(0, 2, 1.6, 700),  # ok but later than the 500 ms period: a deadline miss
        sample(1, 0, 1.3, 50, ErrorCode.OVERLOADED.value),
        sample(1, 1, 1.8, 20, ErrorCode.DEADLINE_EXCEEDED.value),
        sample(1, 2, 2.3, 10_000, TIMEOUT),
        sample(0, 3, 2.1, 300, batch=3),
    ]
    r = summarise(plan, deadline_ms=500, samples=samples)
    assert (r.sent, r.ok, r.warmup_requests) == (6, 3, 1)
    assert r.errors == {"deadline_exceeded": 1, "overloaded": 1, "timeout": 1}
    assert r.sent == r.ok + sum(r.errors.values())
    assert (r.late_replies, r.deadline_exceeded, r.timeouts, r.deadline_misses) == (1, 1, 1, 3)
    assert r.error_rate == pytest.approx(0.5)
    assert (r.offered_rate_hz, r.sent_rate_hz, r.goodput_hz) == (4.0, 3.0, 1.5)
    assert (r.refused, r.refused_rate_hz, r.refusal_ms.max) == (1, 0.5, pytest.approx(50))
    assert r.retry_after_ms.p50 == 250, "the hint the refusal carried"
    # capacity from the ok replies' batch compute times: 1 in 20 ms, 1 in 30 ms, 3 in 40 ms -> median 50 /s
    assert r.capacity_hz == pytest.approx(50.0)
    assert (r.latency_ms.p50, r.latency_ms.max, r.latency_ms.count) == pytest.approx((300, 700, 3))
    assert [p.sent for p in r.per_robot] == [3, 3] and [p.ok for p in r.per_robot] == [3, 0]
    assert r.stages_ms["encoder"].mean == pytest.approx((20 + 30 + 40) / 3)
    assert r.stages_ms["server_total"].max == pytest.approx(350)
    assert r.stages_ms["transport"].p50 == pytest.approx(150), "service time minus the server's own span"
    assert r.batch_size.max == 3


def test_slo_check():
    plan = RunPlan(robots=1, hz=1, duration_s=1)
    good = summarise(plan, 1000, [sample(0, 0, 0.1, 200)])
    failed = summarise(plan, 1000, [sample(0, 0, 0.1, 5, ErrorCode.OVERLOADED.value)])
    assert check_slo([good], p99_ms=250, error_rate=0).passed
    assert "p99 200 ms > 100 ms" in check_slo([good], p99_ms=100, error_rate=None).violations[0]
    assert "no ok reply" in check_slo([failed], p99_ms=1e9, error_rate=None).violations[0]
    assert "error rate 1.000 > 0.5" in check_slo([failed], p99_ms=None, error_rate=0.5).violations[0]
    assert check_slo([failed], p99_ms=None, error_rate=None).passed, "no objective, nothing to violate"


# ---------------------------------------------------------------- payloads and config


@pytest.mark.parametrize("encodings", [("raw", "raw"), ("png", "png"), ("jpeg", "raw")])
def test_pre_encoded_payload_decodes_like_a_fresh_request(small_frame, encodings):
    template = PayloadTemplate(small_frame, *encodings, deadline_ms=250.0)
    request = decode_request(template.payload("run-r1-17", "load-robot-001"))
    assert (request.request_id, request.robot_id, request.deadline_ms) == ("run-r1-17", "load-robot-001", 250.0)
    again = decode_request(template.payload("run-r1-18", "load-robot-001"))
    assert again.request_id == "run-r1-18", "each send gets its own id from the same template"
    np.testing.assert_array_equal(request.frame.depth, small_frame.depth)
    if encodings[0] != "jpeg":
        np.testing.assert_array_equal(request.frame.color, small_frame.color)
    assert request.frame.intrinsics == small_frame.intrinsics and request.frame.capture_time == 7.5


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"transport": "http", "server": "tcp/127.0.0.1:7447"}, "URL like http"),
        ({"server": "http://127.0.0.1:8000"}, "is a URL: a Zenoh endpoint is PROTOCOL/ADDRESS"),
        ({"server": "127.0.0.1:7447"}, "names no protocol.*tcp/127.0.0.1:7447"),
        ({"hz": 0}, "--hz"),
        ({"robots": (1, 0)}, "robot counts"),
        ({"duration": 0.5, "hz": 1}, "sends no request"),
        ({"key_prefix": "rise/*"}, "no wildcards"),
        # nan passed every range check: no request was sent, and the SLO check passed on nothing
        ({"duration": float("nan")}, "--duration must be a finite number"),
        ({"warmup": float("nan")}, "--warmup must be a finite number"),
        ({"timeout": float("nan")}, "--timeout must be a finite number"),
    ],
)
def test_config_says_what_is_wrong(tmp_path, change, message):
    base = {"frames": tmp_path, "transport": "zenoh", "server": "tcp/127.0.0.1:7447"}
    with pytest.raises(ValueError, match=message):
        LoadConfig(**{**base, **change})


def test_usage_error_exits_2(frames_dir, capsys):
    with pytest.raises(SystemExit) as stop:
        rise_load(["--frames", str(frames_dir), "--transport", "http", "--hz", "-1"])
    assert stop.value.code == 2 and "--hz" in capsys.readouterr().err


def test_unreachable_server_exits_2_and_says_what_to_check(frames_dir, capsys):
    url = f"http://127.0.0.1:{free_port()}"
    args = ["--frames", str(frames_dir), "--max-frames", "1", "--transport", "http", "--server", url, "--quiet"]
    interval = sys.getswitchinterval()
    try:
        assert rise_load(args) == 2
        # a robot thread waits at most 1 ms for the GIL, not Python's 5, so the generator's waits stay out
        assert sys.getswitchinterval() == pytest.approx(0.001)
    finally:
        sys.setswitchinterval(interval)
    err = capsys.readouterr().err
    assert url in err and "running" in err


# ---------------------------------------------------------------- against a real server


@pytest.fixture(scope="module")
def server(golden_ckpt, golden_bundle, tmp_path_factory):
    # golden_bundle sits in the session's export cache, so the server starts without exporting
    # admission out of reach (--max-wait-ms): these tests check the report, not this machine's speed
    flags = ("--token", TOKEN, "--max-wait-ms", "600000")
    with ServerProcess(golden_ckpt, tmp_path_factory.mktemp("load-server"), *flags) as process:
        yield process


def requests_total(server, transport: str, outcome: str | None = None) -> float:
    labels = {"transport": transport} if outcome is None else {"transport": transport, "outcome": outcome}
    return metric(server, "rise_requests_total", **labels)


def run_rise_load(server, frames_dir, tmp_path, transport: str, *extra: str) -> dict:
    address = server.url if transport == "http" else server.zenoh_endpoint
    report, plot = tmp_path / f"{transport}.json", tmp_path / f"{transport}.png"
    before = requests_total(server, transport), requests_total(server, transport, "ok")
    started = time.monotonic()
    cli = subprocess.run(
        [
            sys.executable, "-m", "rise_serve.client.loadtest.cli",
            "--frames", str(frames_dir), "--max-frames", "4",
            "--transport", transport, "--server", address, "--token", TOKEN,
            "--hz", "0.5", "--duration", "4", "--warmup", "1", "--timeout", "120",
            "--report", str(report), "--plot", str(plot),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )  # fmt: skip
    return {
        "cli": cli,
        "report": json.loads(report.read_text()) if report.exists() else None,
        "plot": plot,
        "seconds": time.monotonic() - started,
        "server_requests": requests_total(server, transport) - before[0],
        "server_ok": requests_total(server, transport, "ok") - before[1],
    }


@pytest.fixture(scope="module")
def http_run(server, frames_dir, tmp_path_factory):
    extra = ("--robots", "1", "2", "--slo-p99-ms", "600000", "--slo-error-rate", "1")
    return run_rise_load(server, frames_dir, tmp_path_factory.mktemp("http-run"), "http", *extra)


@pytest.fixture(scope="module")
def zenoh_run(server, frames_dir, tmp_path_factory):
    extra = ("--robots", "2", "--slo-p99-ms", "1")
    return run_rise_load(server, frames_dir, tmp_path_factory.mktemp("zenoh-run"), "zenoh", *extra)


@pytest.fixture(params=["http", "zenoh"])
def run(request):
    return request.getfixturevalue(f"{request.param}_run")


def test_report_numbers_add_up(run):
    report = run["report"]
    assert report is not None, run["cli"].stderr
    config = report["config"]
    assert [r["robots"] for r in report["results"]] == config["robots"]
    for r in report["results"]:
        assert r["sent"] == r["ok"] + sum(r["errors"].values())
        assert sum(p["sent"] for p in r["per_robot"]) == r["sent"]
        expected_per_robot = config["hz"] * config["duration_s"]
        assert all(abs(p["sent"] - expected_per_robot) <= 1 for p in r["per_robot"]), "the schedule alone sets sent"
        assert r["sent_rate_hz"] == pytest.approx(r["sent"] / r["duration_s"])
        assert r["goodput_hz"] == pytest.approx(r["ok"] / r["duration_s"])
        assert r["refused"] == r["errors"].get("overloaded", 0)
        assert r["capacity_hz"] > 0
        assert abs(r["sent_rate_hz"] - r["offered_rate_hz"]) <= r["robots"] / r["duration_s"]
        assert r["deadline_misses"] == r["late_replies"] + r["deadline_exceeded"] + r["errors"].get("timeout", 0)
        assert r["late_replies"] <= r["ok"]
        assert r["error_rate"] == pytest.approx((r["sent"] - r["ok"]) / r["sent"])
        lat, service = r["latency_ms"], r["service_ms"]
        assert r["ok"] >= 1, "a slow rate and a long timeout leave the server time to answer"
        assert lat["count"] == r["ok"]
        assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"] < 1000 * config["timeout_s"]
        for q in ("p50", "p90", "p99", "max"):
            assert lat[q] >= service[q], "latency from the intended send includes any lateness of the send"
        assert set(r["stages_ms"]) == {*STAGES, "server_total", "transport"}
        assert r["stages_ms"]["encoder"]["mean"] > 0 and r["stages_ms"]["diffusion"]["mean"] > 0
        assert r["stages_ms"]["server_total"]["max"] <= service["max"]
        assert r["batch_size"]["max"] >= 1


def test_server_saw_every_request_the_report_counts(run):
    results = run["report"]["results"]
    assert run["server_requests"] == sum(r["sent"] + r["warmup_requests"] + r["settle_requests"] for r in results)
    assert run["server_ok"] >= sum(r["ok"] for r in results)


def test_plot_is_a_png(run):
    data = run["plot"].read_bytes()
    assert data.startswith(PNG_SIGNATURE) and len(data) > 10_000


def test_zenoh_prefix_is_discovered(zenoh_run):
    server = zenoh_run["report"]["server"]
    assert server["key_prefix"] == "rise/golden" and server["model_name"] == "golden"


def test_met_slo_exits_0_and_prints_the_summary(http_run):
    cli = http_run["cli"]
    assert cli.returncode == 0, cli.stderr
    assert http_run["report"]["slo"] == {"p99_ms": 600000.0, "error_rate": 1.0, "violations": [], "passed": True}
    assert "p99 ms" in cli.stdout and "queue_wait" in cli.stdout
    assert "goodput/s" in cli.stdout and "refused" in cli.stdout and "capacity/s" in cli.stdout
    assert "measuring" in cli.stderr or "done:" in cli.stderr, "progress is shown while it runs"


def test_violated_slo_exits_1(zenoh_run):
    cli = zenoh_run["cli"]
    assert cli.returncode == 1, cli.stderr
    slo = zenoh_run["report"]["slo"]
    assert slo["passed"] is False and "p99" in slo["violations"][0]
    assert "SLO violated" in cli.stderr


def test_wrong_token_exits_2_and_says_so(server, frames_dir, capsys):
    args = ["--frames", str(frames_dir), "--max-frames", "1", "--transport", "zenoh"]
    assert rise_load([*args, "--server", server.zenoh_endpoint, "--token", "wrong", "--quiet"]) == 2
    assert "token" in capsys.readouterr().err
    assert rise_load([*args, "--server", server.zenoh_endpoint, "--key-prefix", "rise/golden", "--quiet"]) == 2
    assert "token" in capsys.readouterr().err


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="with one core the affinity and the machine agree")
def test_the_report_says_how_many_cores_a_pinned_load_generator_had(frames_dir):
    """A load generator pinned to one core (taskset, a cpuset) may be what limits the rate it
    reached; the report says so beside the machine's count."""
    script = (
        "import json, os, sys\n"
        "from rise_serve.client.loadtest.config import LoadConfig\n"
        "from rise_serve.client.loadtest.report import build_report, check_slo\n"
        "os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})\n"
        "report = build_report(LoadConfig(frames=sys.argv[1], transport='http'), {}, [], check_slo([], None, None))\n"
        "print(json.dumps(report.machine))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script, str(frames_dir)], capture_output=True, text=True, timeout=60, check=True
    )
    machine = json.loads(result.stdout)
    assert (machine["usable_cpus"], machine["cpus"]) == (1, os.cpu_count())
