"""rise-serve: serve a RISE policy to robots over Zenoh and HTTP."""

from __future__ import annotations

import argparse
import logging
import sys

from ..export.bundle import BundleError
from ..protocol.arguments import add_options, build_config
from ..protocol.defaults import LOCAL_HTTP_ADDRESS, LOCAL_ZENOH_ENDPOINT
from .config import ServeConfig

DESCRIPTION = """\
Serve a RISE policy: each RGB-D frame in, a 20-step action chunk (camera frame) out.

--ckpt takes an official checkpoint (exported to ONNX on first start and cached) or a bundle
made by rise-export. Without --ckpt a built-in DEMO model with untrained weights is served,
so the quickstart works in one command; its actions are meaningless.

Concurrent requests from many robots are batched dynamically (--max-batch). Admission keeps
latency bounded: a request the server predicts it cannot answer within its deadline_ms (or
--max-wait-ms, default 1 s) is refused 'overloaded' at once, before its images are decoded,
with a retry hint; an overloaded server answers fewer requests, on time, instead of all late.
"""

EPILOG = f"""\
endpoints:
  HTTP   POST /v1/infer, GET /v1/metadata, /healthz, /readyz, /metrics, /docs
  Zenoh  <prefix>/infer, <prefix>/metadata (queryables), <prefix>/alive/<id> (liveliness)

examples:
  rise-serve                                   # demo model, HTTP {LOCAL_HTTP_ADDRESS}, Zenoh {LOCAL_ZENOH_ENDPOINT}
  rise-serve --ckpt policy_last.ckpt --http 0.0.0.0:8000 --zenoh-listen tcp/0.0.0.0:7447
  rise-serve --ckpt model.rise --no-http --zenoh-connect tcp/router:7447   # behind a Zenoh router
  RISE_SERVE_TOKEN=secret rise-serve --ckpt model.rise
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-serve", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_options(p, ServeConfig)
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    # connecting to a router without a listen endpoint is client mode: no default listener then
    overrides = {"zenoh_listen": ()} if args.zenoh_connect and not args.zenoh_listen else {}
    return build_config(ServeConfig, args, **overrides)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    try:
        config = config_from_args(args)
    except ValueError as exc:
        return _fail(exc)
    # heavy imports (torch, onnxruntime) only once the arguments are valid
    from ..export.exporter import ExportError
    from ..model.checkpoint import CheckpointError
    from .app import RiseServer

    try:  # the model loads while the transports already answer 'starting'; a load failure ends here
        RiseServer(config).serve_forever()
    except (CheckpointError, BundleError, ExportError, FileNotFoundError, ValueError, RuntimeError) as exc:
        return _fail(exc)
    return 0


def _fail(exc: Exception) -> int:
    print(f"rise-serve: error: {exc}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
