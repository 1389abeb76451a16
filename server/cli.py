"""rise-serve: serve a RISE policy to robots over Zenoh and HTTP."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from ..export.bundle import BundleError
from ..export.exporter import ExportError
from ..export.runtime import RuntimeOptions
from ..model.checkpoint import CheckpointError
from .config import ServeConfig
from .engine import EngineConfig

DESCRIPTION = """\
Serve a RISE policy: each RGB-D frame in, a 20-step action chunk (camera frame) out.

--ckpt takes an official checkpoint (exported to ONNX on first start and cached) or a bundle
made by rise-export; a rise-config.json beside the checkpoint (rise-train writes one) gives
its architecture and normalisation. Without --ckpt the built-in demo model is served: a
small RISE trained on simulated demonstrations (rise-sim's pick-the-red-block task), so the
quickstart and rise-demo work in one command. --untrained-demo serves the official-size
architecture with untrained weights instead (for load tests; its actions are meaningless).

Concurrent requests from many robots are batched dynamically (--max-batch, --max-delay-ms).
The queue is bounded (--queue): beyond it requests are refused with 'overloaded' at once.
"""

EPILOG = """\
endpoints:
  HTTP   POST /v1/infer, GET /v1/metadata, /healthz, /readyz, /metrics, /docs
  Zenoh  <prefix>/infer, <prefix>/metadata (queryables), <prefix>/alive/<id> (liveliness)

examples:
  rise-serve                                        # demo model, HTTP :8000, Zenoh tcp/127.0.0.1:7447
  rise-serve --untrained-demo                       # official-size untrained model, for load tests
  rise-serve --ckpt policy_last.ckpt --http 0.0.0.0:8000 --zenoh-listen tcp/0.0.0.0:7447
  rise-serve --ckpt model.rise --no-http --zenoh-connect tcp/router:7447   # behind a Zenoh router
  RISE_SERVE_TOKEN=secret rise-serve --ckpt model.rise
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-serve", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--ckpt", type=Path, help="checkpoint or bundle directory (default: the built-in demo model)")
    p.add_argument(
        "--untrained-demo",
        action="store_true",
        help="serve the official-size model with untrained weights instead of the demo (load tests)",
    )
    p.add_argument(
        "--legacy-ranges",
        action="store_true",
        help="normalisation of checkpoints trained before Feb 2025 (translation +-0.35 m, z 0-0.7 m)",
    )
    net = p.add_argument_group("transports")
    net.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT", help="HTTP address (default %(default)s)")
    net.add_argument("--no-http", action="store_true", help="do not serve HTTP")
    net.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, peer mode (default tcp/127.0.0.1:7447; repeatable)",
    )
    net.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh router to connect to (client mode unless --zenoh-listen is also given; repeatable)",
    )
    net.add_argument("--zenoh-config", type=Path, help="JSON5 Zenoh config to start from (TLS, access control)")
    net.add_argument("--no-zenoh", action="store_true", help="do not serve Zenoh")
    net.add_argument("--key-prefix", help="Zenoh key prefix (default rise/<model-name>)")
    eng = p.add_argument_group("engine")
    eng.add_argument("--max-batch", type=int, default=8, help="largest batch (default %(default)s)")
    eng.add_argument(
        "--max-delay-ms",
        type=float,
        default=5.0,
        help="how long a batch waits for more requests (default %(default)s ms)",
    )
    eng.add_argument(
        "--queue", type=int, default=32, help="admitted requests before 'overloaded' (default %(default)s)"
    )
    eng.add_argument("--preprocess-threads", type=int, default=1, help="RGB-D preprocessing threads (default 1)")
    eng.add_argument("--threads", type=int, default=0, help="CPU threads for torch and ONNX Runtime (0 = all cores)")
    eng.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="inference device (default cpu)")
    sec = p.add_argument_group("security")
    sec.add_argument(
        "--token",
        default=os.environ.get("RISE_SERVE_TOKEN"),
        help="access token clients must present (default: $RISE_SERVE_TOKEN; none = open)",
    )
    sec.add_argument("--max-payload-mb", type=float, default=16.0, help="largest request body (default 16 MiB)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    listen = tuple(args.zenoh_listen or ())
    connect = tuple(args.zenoh_connect or ())
    if not listen and not connect:
        listen = ("tcp/127.0.0.1:7447",)
    return ServeConfig(
        ckpt=args.ckpt,
        untrained_demo=args.untrained_demo,
        http=None if args.no_http else args.http,
        zenoh=not args.no_zenoh,
        zenoh_listen=listen,
        zenoh_connect=connect,
        zenoh_config=args.zenoh_config,
        key_prefix=args.key_prefix,
        engine=EngineConfig(
            max_batch=args.max_batch,
            max_delay_ms=args.max_delay_ms,
            queue_size=args.queue,
            preprocess_threads=args.preprocess_threads,
        ),
        runtime=RuntimeOptions(device=args.device, threads=args.threads),
        token=args.token,
        max_payload_mb=args.max_payload_mb,
        legacy_ranges=args.legacy_ranges,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    try:
        config = config_from_args(args)
        from .app import RiseServer  # heavy imports (torch, onnxruntime) only once the arguments are valid

        server = RiseServer(config)
    except (CheckpointError, BundleError, ExportError, FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"rise-serve: error: {exc}", file=sys.stderr)
        return 2
    server.serve_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
