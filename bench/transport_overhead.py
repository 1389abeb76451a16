"""Wire and transport costs, and throughput with concurrent robots, batching on and off.

    python bench/transport_overhead.py [--requests 30] [--ckpt CKPT]

1. Payload size and encode/decode cost per image encoding on the real 1280x720 frames.
2. Per-request protocol overhead = client round trip - every stage the server reports, for a
   raw 1280x720 frame over Zenoh and HTTP on loopback, against its floor measured in the same
   run, interleaved: a raw Zenoh query of the same payload size to a bare queryable, and the
   same body POSTed to a bare FastAPI/uvicorn endpoint (bench/bare_peers.py). Targets: Zenoh
   <= raw + 1 ms, HTTP <= bare + 2 ms.
3. Throughput (frames/s) with 1, 2, 4, 8 robots sending back to back, with dynamic batching
   (--max-batch 8) and without (--max-batch 1), each in its own server process.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
from bare_peers import KEY, REPLY_BYTES

from common import Server, cpu_line, default_frames, golden_checkpoint, percentile
from rise_serve.client.policy_client import PolicyClient
from rise_serve.protocol.images import decode_image, encode_image
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import HttpTransport, ZenohTransport
from rise_serve.protocol.transport.zenoh_shm import process_pool
from rise_serve.protocol.wire import InferReply

PREFIX = "rise/golden"
WARM_UP = 2  # requests per path before the measured ones


def compression(frames: list) -> None:
    print("\n### Image encodings on the real 1280x720 frames (mean over frames)\n")
    print("| image | encoding | size KiB | vs raw | encode ms (robot) | decode ms (server) |")
    print("|---|---|---|---|---|---|")
    for name, encodings in (("colour", ("raw", "png", "jpeg")), ("depth", ("raw", "png"))):
        raw_size = None
        for encoding in encodings:
            sizes, enc, dec = [], [], []
            for frame in frames:
                array = frame.color if name == "colour" else frame.depth
                start = time.perf_counter()
                data = encode_image(array, encoding)
                enc.append((time.perf_counter() - start) * 1e3)
                start = time.perf_counter()
                decode_image(data, encoding, array.dtype, array.shape)
                dec.append((time.perf_counter() - start) * 1e3)
                sizes.append(len(data))
            size = statistics.mean(sizes) / 1024
            raw_size = raw_size or size
            print(
                f"| {name} | {encoding} | {size:.0f} | {size / raw_size:.2f} | {statistics.median(enc):.2f} | "
                f"{statistics.median(dec):.2f} |"
            )


def server_ms(reply: InferReply) -> float:
    t = reply.timings
    return t.queue_wait + t.decode + t.preprocess + t.encoder + t.transformer + t.diffusion + t.encode


class BarePeers:
    """bench/bare_peers.py's queryable and endpoint, each in its own process."""

    def __init__(self) -> None:
        self.zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.url = f"http://127.0.0.1:{free_port()}"
        script = str(Path(__file__).with_name("bare_peers.py"))
        self.processes = [
            subprocess.Popen([sys.executable, script, "zenoh", self.zenoh_endpoint], stdout=subprocess.PIPE),
            subprocess.Popen(
                [sys.executable, script, "http", self.url.removeprefix("http://")], stdout=subprocess.PIPE
            ),
        ]
        for process in self.processes:
            process.stdout.readline()  # "ready"
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(f"{self.url}/healthz", timeout=1)
                break
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def stop(self) -> None:
        for process in self.processes:
            process.terminate()
            process.wait(30)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def overhead(server: Server, frame, requests: int) -> None:
    import zenoh

    from rise_serve.protocol.wire import InferRequest, encode_request
    from rise_serve.protocol.zenoh_config import zenoh_config

    payload = encode_request(InferRequest("bench-0000", "bench", frame, seed=0))
    peers = BarePeers()
    raw_session = zenoh.open(zenoh_config("client", connect=[peers.zenoh_endpoint]))
    bare_http = httpx.Client(base_url=peers.url)

    def raw_zenoh() -> float:
        start = time.perf_counter()
        for reply in raw_session.get(KEY, payload=payload, timeout=60):
            reply.ok.payload.to_bytes()
        return (time.perf_counter() - start) * 1e3

    def bare_fastapi() -> float:
        start = time.perf_counter()
        answer = bare_http.post("/echo", content=payload, headers={"content-type": "application/msgpack"})
        if answer.status_code != 200 or len(answer.content) != REPLY_BYTES:  # a floor that skipped the body
            raise SystemExit(f"the bare endpoint answered {answer.status_code} with {len(answer.content)} bytes")
        return (time.perf_counter() - start) * 1e3

    clients = {
        "zenoh": PolicyClient(ZenohTransport(PREFIX, (server.zenoh_endpoint,)), "bench", timeout=60),
        "http": PolicyClient(HttpTransport(server.url), "bench", timeout=60),
    }
    floors = {"zenoh": raw_zenoh, "http": bare_fastapi}
    pool = process_pool()
    from_shared_memory = pool.written
    ours: dict[str, list[tuple[float, float]]] = {name: [] for name in clients}
    floor: dict[str, list[float]] = {name: [] for name in clients}
    try:
        for i in range(WARM_UP + requests):
            for name, client in clients.items():
                result = client.infer(frame, seed=i)
                measured = floors[name]()
                if i >= WARM_UP:
                    ours[name].append((result.round_trip_ms, server_ms(result.reply)))
                    floor[name].append(measured)
    finally:
        for client in clients.values():
            client.close()
        raw_session.close()
        bare_http.close()
        peers.stop()
    from_shared_memory = pool.written - from_shared_memory
    size = len(payload) / (1 << 20)
    print(f"\n### Protocol overhead, raw 1280x720 frame ({size:.1f} MiB), {requests} requests each, interleaved\n")
    print("| path | round trip median ms | server stages median ms | overhead min ms | overhead median ms "
          "| overhead p90 ms |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    names = {"zenoh": ("raw Zenoh query, bare queryable", "rise-serve over Zenoh"),
             "http": ("bare FastAPI/uvicorn POST", "rise-serve over HTTP")}  # fmt: skip
    deltas = {}
    for name in clients:
        base = floor[name]
        over = [r - s for r, s in ours[name]]
        print(f"| {names[name][0]} | {statistics.median(base):.1f} | 0 | {min(base):.2f} | "
              f"{statistics.median(base):.2f} | {percentile(base, 90):.2f} |")  # fmt: skip
        rtt, stages = statistics.median(r for r, _ in ours[name]), statistics.median(s for _, s in ours[name])
        print(f"| {names[name][1]} | {rtt:.1f} | {stages:.1f} | {min(over):.2f} | {statistics.median(over):.2f} | "
              f"{percentile(over, 90):.2f} |")  # fmt: skip
        deltas[name] = statistics.median(over) - statistics.median(base)
    print("\n| transport | overhead above its floor, median ms | target |")
    print("|---|---|---|")
    print(f"| zenoh | {deltas['zenoh']:.2f} | <= 1 |")
    print(f"| http | {deltas['http']:.2f} | <= 2 |")
    # the robot's payloads go from zenoh shared memory where it works (docs/protocol.md); say whether it did
    print(f"\nrise-serve's Zenoh requests sent from shared memory: {from_shared_memory} of {WARM_UP + requests}")


def throughput(server: Server, frames: list, robots: int, seconds: float) -> float:
    done = []
    stop = time.monotonic() + seconds
    lock = threading.Lock()

    def robot(i: int) -> None:
        client = PolicyClient(ZenohTransport(PREFIX, (server.zenoh_endpoint,)), f"r{i}", timeout=120)
        k = 0
        while time.monotonic() < stop:
            result = client.infer(frames[(i + k) % len(frames)], seed=k)
            if isinstance(result.reply, InferReply):
                with lock:
                    done.append(time.monotonic())
            k += 1
        client.close()

    start = time.monotonic()
    threads = [threading.Thread(target=robot, args=(i,)) for i in range(robots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return len(done) / (time.monotonic() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--requests", type=int, default=30)
    p.add_argument("--seconds", type=float, default=20.0, help="per throughput cell")
    p.add_argument("--ckpt", type=Path, default=None)
    p.add_argument("--only-overhead", action="store_true", help="skip the compression and throughput parts")
    args = p.parse_args()
    print(cpu_line())
    recorded = RecordedFrames(default_frames())
    frames = [recorded.frame(i) for i in recorded.indices[::3]]
    if not args.only_overhead:
        compression(frames)
    ckpt = args.ckpt or golden_checkpoint(Path("/tmp/rise-bench/golden.ckpt"))
    server = Server(ckpt, "--max-batch", "8", "--max-delay-ms", "5", "--max-wait-ms", "600000")
    try:
        overhead(server, frames[0], args.requests)
        if args.only_overhead:
            return
        on = {n: throughput(server, frames, n, args.seconds) for n in (1, 2, 4, 8)}
    finally:
        server.stop()
    server = Server(ckpt, "--max-batch", "1", "--max-delay-ms", "0", "--max-wait-ms", "600000")
    try:
        off = {n: throughput(server, frames, n, args.seconds) for n in (1, 2, 4, 8)}
    finally:
        server.stop()
    print(f"\n### Throughput, robots sending back to back over Zenoh ({args.seconds:.0f} s per cell), frames/s\n")
    print("| robots | batching on (max 8, 5 ms) | batching off (max 1) |")
    print("|---|---|---|")
    for n in on:
        print(f"| {n} | {on[n]:.2f} | {off[n]:.2f} |")


if __name__ == "__main__":
    main()
