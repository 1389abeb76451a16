"""rise-serve as a real process, over real HTTP and Zenoh on loopback."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
import zenoh
from helpers import GOLDEN_PREFIX, GOLDEN_TOKEN, ServerProcess, metric

from rise_serve.client import ClientConfig, RiseClient
from rise_serve.client.policy_client import PolicyClient
from rise_serve.protocol.frames import RGBD
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import HttpTransport, TransportError, ZenohTransport
from rise_serve.protocol.wire import (
    CONTENT_TYPE,
    ErrorCode,
    ErrorReply,
    InferReply,
    InferRequest,
    decode_reply,
    encode_request,
)
from rise_serve.protocol.zenoh_config import zenoh_config

TOKEN = GOLDEN_TOKEN
PREFIX = GOLDEN_PREFIX


@pytest.fixture(scope="module")
def server(golden_server):
    return golden_server


@pytest.fixture(scope="module")
def frames(frames_dir):
    return RecordedFrames(frames_dir)


def clients(server, token=TOKEN, robot="robot-a"):
    return {
        "http": PolicyClient(HttpTransport(server.url, token), robot, timeout=60),
        "zenoh": PolicyClient(ZenohTransport(PREFIX, (server.zenoh_endpoint,), token), robot, timeout=60),
    }


@pytest.fixture(scope="module")
def both(server):
    made = clients(server)
    yield made
    for client in made.values():
        client.close()


def raw_call(server, transport: str, payload: bytes, token: str | None = TOKEN) -> ErrorReply | InferReply:
    t = (
        HttpTransport(server.url, token)
        if transport == "http"
        else ZenohTransport(PREFIX, (server.zenoh_endpoint,), token)
    )
    try:
        return decode_reply(t.infer(payload, 60))
    finally:
        t.close()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_actions_equal_rise_infer(server, both, frames, golden_ckpt, tmp_path, transport):
    out = tmp_path / "cli.npz"
    cli = subprocess.run(
        [
            sys.executable,
            "-m",
            "rise_serve.export.infer_cli",
            "--ckpt",
            str(golden_ckpt),
            "--frames",
            str(frames.root),
            "--index",
            "3",
            "--seed",
            "5",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert cli.returncode == 0, cli.stderr
    result = both[transport].infer(frames.frame(3), seed=5)
    assert isinstance(result.reply, InferReply), result.reply
    chunk = result.reply.chunk
    assert chunk.actions.shape == (20, 10) and chunk.actions.dtype == np.float32
    assert chunk.layout == ("x", "y", "z", "r00", "r01", "r02", "r10", "r11", "r12", "width")
    assert chunk.frame == "camera" and chunk.request_id == result.request_id
    np.testing.assert_allclose(chunk.actions, np.load(out)["actions"], atol=1e-6, rtol=0)
    t = result.reply.timings
    assert t.preprocess > 0 and t.encoder > 0 and t.diffusion > 0 and t.batch_size >= 1
    assert result.round_trip_ms >= t.queue_wait + t.compute_ms, "the stages fit inside the round trip"
    assert result.request_id in server.log(), "logs carry request ids"


def test_golden_actions_over_the_wire(both, frames, golden):
    result = both["zenoh"].infer(frames.frame(0), noise=golden["noise"][0])
    np.testing.assert_allclose(result.reply.chunk.actions, golden["actions_camera"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_metadata(both, golden_bundle, transport):
    meta = both[transport].metadata()
    assert meta.model_id == golden_bundle.model_id
    assert meta.model_name == "golden" and meta.untrained is False
    assert meta.horizon == 20 and meta.action_dim == 10 and meta.action_frame == "camera"
    assert meta.processing["workspace_max"] == [0.5, 0.5, 1.0]
    assert meta.processing["trans_min"] == [-0.5, -0.5, 0.0]
    assert meta.inputs["depth"]["dtype"] == "uint16"
    assert meta.protocol_version == 1


def test_health_readiness_and_liveliness(server, golden_bundle):
    assert httpx.get(f"{server.url}/healthz").json() == {"status": "alive"}
    ready = httpx.get(f"{server.url}/readyz")
    assert ready.status_code == 200 and ready.json() == {"ready": True, "state": "ready"}
    session = zenoh.open(zenoh_config("client", connect=[server.zenoh_endpoint]))
    try:
        alive = [str(r.ok.key_expr) for r in session.liveliness().get(f"{PREFIX}/alive/**", timeout=5) if r.ok]
    finally:
        session.close()
    assert len(alive) == 1 and alive[0].startswith(f"{PREFIX}/alive/")


def test_what_loading_made_is_kept_out_of_garbage_collection(server):
    """A full collection over torch's, onnxruntime's and the model's objects stopped every thread
    for 80-110 ms under load; the server freezes them once it is warmed up (server/app.py)."""
    ready = [line for line in server.log().splitlines() if "ready: model" in line]
    assert len(ready) == 1, server.log()
    frozen = int(ready[0].split("; ")[-1].split()[0])
    assert frozen > 50_000, ready[0]  # torch alone tracks tens of thousands of objects once imported


def test_under_a_token_only_health_and_counters_are_public(server, golden_bundle):
    """docs/protocol.md, 'What is public': the model's identity and the API pages need the token."""
    authorized = {"authorization": f"Bearer {TOKEN}"}
    assert "model_id" not in httpx.get(f"{server.url}/readyz").json()
    assert httpx.get(f"{server.url}/readyz", headers=authorized).json()["model_id"] == golden_bundle.model_id
    for page in ("/docs", "/redoc", "/openapi.json"):
        assert httpx.get(f"{server.url}{page}").status_code == 404, page
    text = httpx.get(f"{server.url}/metrics").text
    assert "rise_requests_total" in text and "rise_queue_depth" in text
    assert golden_bundle.model_id not in text and "rise_model_info{" not in text


def test_metrics_move(server, both, frames):
    before = metric(server, "rise_requests_total", transport="http", outcome="ok")
    stage_before = metric(server, "rise_stage_seconds_count", stage="diffusion")
    both["http"].infer(frames.frame(1), seed=1)
    assert metric(server, "rise_requests_total", transport="http", outcome="ok") == before + 1
    assert metric(server, "rise_stage_seconds_count", stage="diffusion") == stage_before + 1
    assert metric(server, "rise_ready") == 1


def request_bytes(frame: RGBD, **fields) -> bytes:
    message = msgpack.unpackb(encode_request(InferRequest("bad-1", "robot-bad", frame, seed=0)))
    message.update(fields)
    return msgpack.packb(message, use_bin_type=True)


def far_frame(frame: RGBD) -> RGBD:
    return RGBD(color=frame.color, depth=np.full_like(frame.depth, 2800), intrinsics=frame.intrinsics)


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_every_error_code_from_a_real_bad_request(server, frames, transport):
    frame = frames.frame(0)
    small = RGBD(color=frame.color[::4, ::4].copy(), depth=frame.depth[::4, ::4].copy(), intrinsics=frame.intrinsics)
    cases = {
        ErrorCode.BAD_REQUEST: (b"\x93not msgpack", TOKEN),
        ErrorCode.UNSUPPORTED_VERSION: (request_bytes(small, v=99), TOKEN),
        ErrorCode.UNAUTHORIZED: (request_bytes(small), "wrong-token"),
        ErrorCode.PAYLOAD_TOO_LARGE: (b"\0" * (7 << 20), TOKEN),
        ErrorCode.EMPTY_WORKSPACE: (encode_request(InferRequest("e-1", "robot-bad", far_frame(small), seed=0)), TOKEN),
        # no server answers within 1 ms: refused at arrival, with a hint (deadline_exceeded, for a
        # request admitted that then waits too long, and internal, which no request can cause, are
        # in test_engine.py)
        ErrorCode.OVERLOADED: (
            encode_request(InferRequest("d-1", "robot-bad", small, seed=0, deadline_ms=1)),
            TOKEN,
        ),
    }
    for code, (payload, token) in cases.items():
        reply = raw_call(server, transport, payload, token)
        assert isinstance(reply, ErrorReply), f"{code}: {reply}"
        assert reply.code is code, f"expected {code}, got {reply.code}: {reply.message}"
        assert reply.message, "errors say what to fix"
        assert (reply.retry_after_ms is not None) == (code is ErrorCode.OVERLOADED), "retryable refusals say when"
    missing = raw_call(server, transport, request_bytes(small), None)
    assert missing.code is ErrorCode.UNAUTHORIZED and missing.message.startswith("missing access token")
    assert "ClientConfig(token=...)" in missing.message, "the Python fix, not only the wire-level one"
    # shapes and fields are validated one by one
    for bad in (
        {"depth_scale": -1.0},
        {"intrinsics": [float("nan"), 1.0, 2.0, 3.0]},
        {"robot_id": ""},
        {"color": {"encoding": "raw", "dtype": "|u1", "shape": [10, 10, 3], "data": b"12"}},
        {"noise": {"dtype": "<f4", "shape": [3, 10], "data": b"\0" * 120}},
        {"noise": {"dtype": "<f4", "shape": [20, 10], "data": np.full((20, 10), 3e38, np.float32).tobytes()}},
    ):
        reply = raw_call(server, transport, request_bytes(small, **bad))
        assert reply.code is ErrorCode.BAD_REQUEST, (bad, reply)
    # and the server keeps serving
    good = raw_call(server, transport, encode_request(InferRequest("ok-1", "robot-good", small, seed=0)))
    assert isinstance(good, InferReply)


def test_http_status_codes(server, frames):
    headers = {"authorization": f"Bearer {TOKEN}", "content-type": CONTENT_TYPE}
    assert httpx.post(f"{server.url}/v1/infer", content=b"junk", headers=headers).status_code == 400
    assert httpx.post(f"{server.url}/v1/infer", content=b"junk").status_code == 401
    assert httpx.get(f"{server.url}/v1/metadata").status_code == 401
    big = httpx.post(f"{server.url}/v1/infer", content=b"\0" * (7 << 20), headers=headers)
    assert big.status_code == 413 and decode_reply(big.content).code is ErrorCode.PAYLOAD_TOO_LARGE
    frame = frames.frame(0)
    hurried = encode_request(InferRequest("h-1", "robot-h", frame, seed=0, deadline_ms=1))
    refused = httpx.post(f"{server.url}/v1/infer", content=hurried, headers=headers)
    assert refused.status_code == 503 and int(refused.headers["retry-after"]) >= 1
    assert decode_reply(refused.content).retry_after_ms >= 1


def test_a_wrong_prefix_is_told_which_prefixes_answer(server, frames):
    transport = ZenohTransport("rise/policy_last", (server.zenoh_endpoint,), TOKEN)
    try:
        with pytest.raises(TransportError) as err:
            transport.metadata(10)
    finally:
        transport.close()
    assert "rise-serve answers here under rise/golden, not rise/policy_last" in str(err.value)
    # and RiseClient's status carries it while it holds the arm
    config = ClientConfig(endpoint=server.zenoh_endpoint, key_prefix="rise/policy_last", token=TOKEN)
    frame = frames.frame(0)
    with RiseClient(config) as client:
        deadline = time.monotonic() + 30
        while client.status.error is None and time.monotonic() < deadline:
            assert not client.step(frame).is_move
            time.sleep(0.05)
        error = client.status.error
    assert error is not None and "under rise/golden" in error and "key_prefix" in error, error


def test_zenoh_queries_never_hang(server):
    session = zenoh.open(zenoh_config("client", connect=[server.zenoh_endpoint]))
    try:
        replies = list(session.get(f"{PREFIX}/infer", payload=b"garbage", attachment=TOKEN.encode(), timeout=30))
        # a query nobody answers ends in one err reply too (zenoh's timeout): the server's own error says it answered
        assert len(replies) == 1 and replies[0].err is not None
        reply = decode_reply(replies[0].err.payload.to_bytes())
        assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.BAD_REQUEST, reply
    finally:
        session.close()


def test_eight_concurrent_robots_are_batched(server, frames):
    batches_before = metric(server, "rise_batch_size_count")
    singles_before = metric(server, "rise_batch_size_bucket", le="1.0")
    robots = [clients(server, robot=f"robot-{i}")["http" if i % 2 else "zenoh"] for i in range(8)]
    barrier = threading.Barrier(8)

    def one(i: int):
        barrier.wait()
        return robots[i].infer(frames.frame(i), seed=i)

    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(one, range(8)))
    for robot in robots:
        robot.close()
    assert all(isinstance(r.reply, InferReply) for r in results), [r.reply for r in results]
    assert len({r.request_id for r in results}) == 8
    assert max(r.reply.timings.batch_size for r in results) > 1
    batches = metric(server, "rise_batch_size_count") - batches_before
    singles = metric(server, "rise_batch_size_bucket", le="1.0") - singles_before
    assert batches < 8 and batches - singles >= 1, "some requests must have shared a batch"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_compute_threads_run_below_the_threads_that_answer(server, both, frames):
    both["zenoh"].infer(frames.frame(0), seed=0)  # the preprocessing thread starts with the first request
    pid = server.process.pid
    nice = {int(task.name): int(Path(task, "stat").read_text().rsplit(")", 1)[1].split()[16])
            for task in Path(f"/proc/{pid}/task").iterdir()}  # fmt: skip
    main = nice[pid]
    lowered = [tid for tid, value in nice.items() if value == min(19, main + 5)]
    # the inference worker, the preprocessing thread and ONNX Runtime's pool threads (one per session)
    assert len(lowered) >= 3, nice
    assert sum(value == main for value in nice.values()) >= 3, "the main, Zenoh and HTTP intake threads stay"
    assert set(nice.values()) <= {main, min(19, main + 5)}, "each lowered once, never twice"


def test_overload_is_refused_at_once(server, frames):
    """A burst beyond the queue (8) is partly refused, and refusals do not wait for inference.

    Measured against the server itself, not a clock bound: the first refusal arrives before the
    first served reply (which needs a whole inference), and every refusal was made at admission,
    before decoding (the server counts it as queue_full).
    """
    frame = frames.frame(2)
    small = RGBD(color=frame.color[::4, ::4].copy(), depth=frame.depth[::4, ::4].copy(), intrinsics=frame.intrinsics)
    payload = encode_request(InferRequest("o-1", "robot-flood", small, seed=0))
    refusals_before = metric(server, "rise_refusals_total", reason="queue_full")
    barrier = threading.Barrier(16)
    start = time.monotonic()

    def one(_):
        barrier.wait()
        reply = raw_call(server, "http", payload)
        return reply, time.monotonic() - start

    with ThreadPoolExecutor(16) as pool:
        results = list(pool.map(one, range(16)))
    refused = [t for r, t in results if isinstance(r, ErrorReply) and r.code is ErrorCode.OVERLOADED]
    served = [t for r, t in results if isinstance(r, InferReply)]
    assert refused and served, "a queue of 8 must refuse some of 16 simultaneous requests and serve others"
    assert len(refused) + len(served) == 16, [r for r, _ in results]
    assert min(refused) < min(served), "a refusal does not wait for inference"
    assert all(r.retry_after_ms for r, _ in results if isinstance(r, ErrorReply)), "refusals say when to retry"
    assert metric(server, "rise_refusals_total", reason="queue_full") - refusals_before == len(refused)


def test_graceful_shutdown_finishes_in_flight_work_and_http_keeps_answering(
    golden_ckpt, golden_bundle, frames, tmp_path
):
    """SIGTERM drains: the request in flight is answered; meanwhile HTTP stays up, /readyz says
    503 draining and new requests get 'overloaded' with Retry-After, over HTTP and Zenoh."""
    grace = 3.0  # how long the drain lasts at least, so the probes below meet it on any machine
    process = ServerProcess(
        golden_ckpt, tmp_path, "--max-delay-ms", "0", "--max-wait-ms", "600000", "--drain-grace-s", str(grace)
    ).start()
    client = PolicyClient(HttpTransport(process.url), "robot-last", timeout=60)
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("r", client.infer(frames.frame(4), seed=4)))
    worker.start()
    deadline = time.monotonic() + 60
    while metric(process, "rise_queue_depth") < 1:  # admitted (and computing), on any machine
        assert time.monotonic() < deadline and worker.is_alive(), "the request was never admitted"
        time.sleep(0.01)
    signalled = time.monotonic()
    process.process.send_signal(signal.SIGTERM)
    ready = httpx.get(f"{process.url}/readyz", timeout=5)
    while ready.status_code == 200 and time.monotonic() - signalled < grace / 2:  # until the signal is handled
        time.sleep(0.05)
        ready = httpx.get(f"{process.url}/readyz", timeout=5)
    late = raw_infer(process, "http", frames.frame(5))
    late_zenoh = raw_infer(process, "zenoh", frames.frame(5))
    probed = time.monotonic() - signalled
    code = process.stop()
    worker.join(60)
    client.close()
    assert probed < grace, "the probes ran inside the grace period"
    assert ready.status_code == 503 and ready.json()["state"] == "draining"
    for reply in (late, late_zenoh):
        assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.OVERLOADED, reply
        assert "shutting down" in reply.message and reply.retry_after_ms
    assert code == 0
    assert isinstance(result["r"].reply, InferReply)
    assert "draining" in process.log() and "stopped" in process.log()


def test_a_second_stop_signal_stops_without_computing_the_queue(golden_ckpt, golden_bundle, frames, tmp_path):
    """The first SIGTERM drains (every admitted request is computed); a second stops at once: the
    running batch finishes, every other admitted request is answered 'overloaded' unrun."""
    process = ServerProcess(
        golden_ckpt, tmp_path, "--max-batch", "1", "--max-delay-ms", "0", "--max-wait-ms", "600000", zenoh=False
    ).start()
    sent = 16  # at batch 1, well over a second of work on any CPU

    def ask(i: int) -> ErrorReply | InferReply | TransportError:
        transport = HttpTransport(process.url)
        try:
            return decode_reply(
                transport.infer(encode_request(InferRequest(f"q-{i}", "robot-q", frames.frame(i), seed=i)), 120)
            )
        except TransportError as exc:  # the process may exit before a refusal is written out
            return exc
        finally:
            transport.close()

    with ThreadPoolExecutor(sent) as pool:
        replies = [pool.submit(ask, i) for i in range(sent)]
        deadline = time.monotonic() + 60
        while metric(process, "rise_queue_depth") < sent // 2:  # a queue behind the one computing
            assert time.monotonic() < deadline, "the requests were never admitted"
            time.sleep(0.01)
        process.process.send_signal(signal.SIGTERM)
        time.sleep(0.1)
        process.process.send_signal(signal.SIGTERM)
        code = process.process.wait(60)
        answers = [r.result(60) for r in replies]
    chunks = [a for a in answers if isinstance(a, InferReply)]
    refused = [a for a in answers if isinstance(a, ErrorReply)]
    assert code == 0 and "second stop signal" in process.log()
    assert len(chunks) < sent and refused, f"{len(chunks)} computed: the queue was worked through"
    # admitted and abandoned ("another replica"), or arriving after the first signal ("shutting down")
    assert all(r.code is ErrorCode.OVERLOADED and r.retry_after_ms for r in refused), refused
    assert any("another replica" in r.message for r in refused), refused


def raw_infer(process: ServerProcess, transport: str, frame: RGBD) -> ErrorReply | InferReply:
    t = HttpTransport(process.url) if transport == "http" else ZenohTransport(PREFIX, (process.zenoh_endpoint,))
    try:
        return decode_reply(t.infer(encode_request(InferRequest("late-1", "robot-late", frame, seed=0)), 30))
    finally:
        t.close()


def test_the_untrained_demo_model_is_served_and_labelled(tmp_path, frames):
    process = ServerProcess(None, tmp_path, "--untrained-demo", "--max-wait-ms", "600000", zenoh=False).start(
        timeout_s=900
    )
    try:
        client = PolicyClient(HttpTransport(process.url), "robot-demo", timeout=60)
        meta = client.metadata()
        result = client.infer(frames.frame(0), seed=0)
        client.close()
        docs = httpx.get(f"{process.url}/openapi.json").json()  # served without a token
        ready = httpx.get(f"{process.url}/readyz").json()
    finally:
        process.stop()
    assert {"/v1/infer", "/v1/metadata", "/healthz", "/readyz", "/metrics"} <= set(docs["paths"])
    assert CONTENT_TYPE in docs["paths"]["/v1/infer"]["post"]["requestBody"]["content"]
    assert ready["model_id"] == meta.model_id
    assert meta.untrained is True and meta.model_name == "rise-demo-untrained"
    assert isinstance(result.reply, InferReply) and result.reply.chunk.model_id == meta.model_id
    log = process.log()
    assert "DEMO model" in log and "untrained" in log
    # the first start exported the demo model: a log gets one line per stage, not a redrawn bar
    assert "\r" not in log
    assert "about a minute on a CPU" in log and "export 5/5: verifying parity" in log and "export finished" in log


def test_replies_carry_input_diagnostics_and_metrics_count_warnings(server, both, frames):
    frame = frames.frame(0)
    reply = both["http"].infer(frame, seed=1).reply
    assert isinstance(reply, InferReply) and reply.diagnostics is not None
    d = reply.diagnostics
    assert d.pixels_with_depth == np.count_nonzero(frame.depth) and d.pixels == frame.depth.size
    assert d.tokens == reply.chunk.num_tokens and d.voxels is not None and d.voxels > d.tokens
    assert d.warnings == ()
    before = metric(server, "rise_input_warnings_total", code="depth_scale", robot="robot-a")
    millimetres_as_metres = RGBD(frame.color, frame.depth, frame.intrinsics, depth_scale=1.0)
    error = both["zenoh"].infer(millimetres_as_metres, seed=1).reply
    assert isinstance(error, ErrorReply) and error.code is ErrorCode.EMPTY_WORKSPACE
    assert error.diagnostics is not None and error.diagnostics.codes == ("depth_scale",)
    assert error.diagnostics.tokens is None and error.diagnostics.depth_median_m > 100
    assert metric(server, "rise_input_warnings_total", code="depth_scale", robot="robot-a") == before + 1


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def chromium(tmp_path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.iterdir()))}"
    command = [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--window-size=1400,900", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=180)


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (apt-get install -y chromium; .ci/run does)")
def test_the_debug_page_in_a_real_browser_while_two_robots_send_frames(server, frames, tmp_path):
    from PIL import Image

    stop = threading.Event()
    answered: dict[str, int] = {"arm-left": 0, "arm-right": 0}
    robots = [
        PolicyClient(HttpTransport(server.url, TOKEN), "arm-left", timeout=60),
        PolicyClient(ZenohTransport(PREFIX, (server.zenoh_endpoint,), TOKEN), "arm-right", timeout=60),
    ]

    def send(client: PolicyClient) -> None:
        while not stop.is_set():
            if isinstance(client.infer(frames.frame(answered[client.robot_id] % 3), seed=0).reply, InferReply):
                answered[client.robot_id] += 1

    threads = [threading.Thread(target=send, args=(robot,), daemon=True) for robot in robots]
    for thread in threads:
        thread.start()
    try:
        deadline = time.monotonic() + 120
        while min(answered.values()) == 0 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert min(answered.values()) > 0, answered
        # the token in the address once: the page moves it into a cookie and redirects
        dom = chromium(tmp_path, "--dump-dom", f"{server.url}/debug?token={TOKEN}")
        assert dom.returncode == 0, dom.stderr[-2000:]
        for robot in answered:
            assert f'data-robot="{robot}"' in dom.stdout, dom.stdout[-3000:]
            assert f'href="/debug/robots/{robot}/view.png"' in dom.stdout
        assert TOKEN not in dom.stdout
        shot = tmp_path / "page.png"
        result = chromium(tmp_path, f"--screenshot={shot}", f"{server.url}/debug?token={TOKEN}")
        assert result.returncode == 0 and shot.stat().st_size > 10_000, result.stderr[-2000:]
        # the view as the browser shows it: a drawing with the orange token cells
        view_shot = tmp_path / "view.png"
        result = chromium(
            tmp_path, f"--screenshot={view_shot}", f"{server.url}/debug/robots/arm-right/view.png?token={TOKEN}"
        )
        assert result.returncode == 0, result.stderr[-2000:]
        pixels = np.asarray(Image.open(view_shot).convert("RGB")).astype(int)
        r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
        assert np.count_nonzero((r > 200) & (g > 80) & (g < 200) & (b < 110) & (r - b > 120)) > 200
    finally:
        stop.set()
        for thread in threads:
            thread.join(60)
        for robot in robots:
            robot.close()
    assert httpx.get(f"{server.url}/debug", timeout=10).status_code == 401
    assert httpx.get(f"{server.url}/debug?token=wrong", timeout=10).status_code == 401
    # the cookie the page sets opens the page, but is not the token: a leaked cookie opens no API
    cookie = httpx.get(f"{server.url}/debug?token={TOKEN}", timeout=10).cookies["rise_debug_token"]
    assert cookie != TOKEN and TOKEN not in cookie
    assert httpx.get(f"{server.url}/debug", cookies={"rise_debug_token": cookie}, timeout=10).status_code == 200
    assert httpx.get(f"{server.url}/debug", cookies={"rise_debug_token": "forged"}, timeout=10).status_code == 401
    api = httpx.get(f"{server.url}/v1/metadata", headers={"Authorization": f"Bearer {cookie}"}, timeout=10)
    assert api.status_code == 401
    page = httpx.get(f"{server.url}/debug", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10)
    assert page.status_code == 200 and "arm-left" in page.text and "<script" not in page.text
    assert "http://" not in page.text.replace(server.url, "") and "https://" not in page.text  # nothing external
