"""Wire and transport costs, and throughput with concurrent robots, batching on and off.

    python bench/transport_overhead.py [--requests 30] [--ckpt CKPT]

1. Payload size and encode/decode cost per image encoding on the real 1280x720 frames.
2. Per-request transport overhead = client round trip - the server's own time (all stages
   it reports), for a raw 1280x720 frame over Zenoh and HTTP on loopback.
3. Throughput (frames/s) with 1, 2, 4, 8 robots sending back to back, with dynamic batching
   (--max-batch 8) and without (--max-batch 1), each in its own server process.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time
from pathlib import Path

from common import Server, default_frames, golden_checkpoint, percentile
from rise_serve.client.policy_client import PolicyClient
from rise_serve.protocol.images import decode_image, encode_image
from rise_serve.protocol.recordings.reader import RecordedFrames
from rise_serve.protocol.transport import HttpTransport, ZenohTransport
from rise_serve.protocol.wire import InferReply

PREFIX = "rise/golden"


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


def overhead(server: Server, frame, requests: int) -> None:
    print(f"\n### Transport overhead per request, raw 1280x720 frame ({requests} requests each, interleaved)\n")
    print("| transport | round trip median ms | server time median ms | overhead median ms | overhead p90 ms |")
    print("|---|---|---|---|---|")
    clients = {
        "zenoh": PolicyClient(ZenohTransport(PREFIX, (server.zenoh_endpoint,)), "bench", timeout=60),
        "http": PolicyClient(HttpTransport(server.url), "bench", timeout=60),
    }
    rows = {name: [] for name in clients}
    for i in range(requests + 2):
        for name, client in clients.items():
            result = client.infer(frame, seed=i)
            if i >= 2:  # warm-up
                rows[name].append((result.round_trip_ms, server_ms(result.reply)))
    for name, values in rows.items():
        rtt = [r for r, _ in values]
        srv = [s for _, s in values]
        over = [r - s for r, s in values]
        print(
            f"| {name} | {statistics.median(rtt):.1f} | {statistics.median(srv):.1f} | "
            f"{statistics.median(over):.2f} | {percentile(over, 90):.2f} |"
        )
    for client in clients.values():
        client.close()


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
    args = p.parse_args()
    recorded = RecordedFrames(default_frames())
    frames = [recorded.frame(i) for i in recorded.indices[::3]]
    compression(frames)
    ckpt = args.ckpt or golden_checkpoint(Path("/tmp/rise-bench/golden.ckpt"))
    server = Server(ckpt, "--max-batch", "8", "--max-delay-ms", "5")
    try:
        overhead(server, frames[0], args.requests)
        on = {n: throughput(server, frames, n, args.seconds) for n in (1, 2, 4, 8)}
    finally:
        server.stop()
    server = Server(ckpt, "--max-batch", "1", "--max-delay-ms", "0")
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
