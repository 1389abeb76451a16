"""rise-router: a Zenoh router in a Python process, for platforms without zenohd."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import zenoh

from ..protocol.addresses import check_zenoh_endpoint
from ..protocol.arguments import add_options, build_config
from ..protocol.command_line import EXIT_USAGE, add_log_level, configure_logging
from ..protocol.options import option
from ..protocol.zenoh_config import zenoh_config, zenoh_error_text
from .listeners import busy_zenoh_port

log = logging.getLogger("rise_serve.router")

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"

DESCRIPTION = f"""\
Run a Zenoh router: robots and rise-serve replicas connect to it in client mode, and it
routes each robot's queries to the replica that the robot picked (docs/deploy.md).

It is a zenoh-python session in router mode, so it needs nothing beyond this package: no
zenohd binary, but also no zenohd plugins (REST, storages). Several routers form a mesh
when each --connect's the others.

Without --config and --listen it listens on {DEFAULT_LISTEN}. With --config FILE (JSON5,
e.g. deploy/zenoh/router.json5, or the TLS and access-control examples next to it), the
file's endpoints are kept unless --listen / --connect replace them. Multicast scouting is
off unless the config file turns it on. Stops on SIGINT or SIGTERM.
"""

EPILOG = """\
examples:
  rise-router                                               # tcp/0.0.0.0:7447
  rise-router --listen tcp/0.0.0.0:7447 --connect tcp/router-b:7447     # a two-router mesh
  rise-router --config deploy/zenoh/router-tls.json5                     # TLS, mutual auth

then:
  rise-serve --ckpt model.rise --zenoh-connect tcp/ROUTER:7447      # each replica, client mode
"""


@dataclass(frozen=True)
class RouterConfig:
    listen: tuple[str, ...] = option(
        "endpoint to accept clients and peers on (repeatable; not listened on by default with --config)",
        (DEFAULT_LISTEN,),
        metavar="ENDPOINT",
        repeatable=True,
    )
    connect: tuple[str, ...] = option(
        "another router to mesh with (repeatable)", (), metavar="ENDPOINT", repeatable=True
    )
    config: Path | None = option("JSON5 Zenoh config to start from (TLS, ACL)", None, metavar="FILE")

    def __post_init__(self) -> None:
        for endpoint in self.listen:
            check_zenoh_endpoint(endpoint, "--listen")
        for endpoint in self.connect:
            check_zenoh_endpoint(endpoint, "--connect")
        if self.config is not None and not self.config.is_file():
            raise FileNotFoundError(f"zenoh config file {self.config} does not exist")
        if not self.listen and self.config is None:
            raise ValueError("a router needs a listen endpoint or a config file that has one")

    def zenoh(self) -> zenoh.Config:
        return zenoh_config("router", self.listen, self.connect, config_file=str(self.config) if self.config else None)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rise-router", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_options(p, RouterConfig)
    add_log_level(p)
    return p


def config_from_args(args: argparse.Namespace) -> RouterConfig:
    # a config file brings its own endpoints: the default listener only without one
    overrides = {"listen": ()} if args.config is not None and not args.listen else {}
    return build_config(RouterConfig, args, **overrides)


def _on_transport(event: zenoh.TransportEvent) -> None:
    change = "connected" if event.kind == zenoh.SampleKind.PUT else "disconnected"
    log.info("%s %s %s", change, event.transport.whatami, event.transport.zid)


def _endpoints(config: zenoh.Config, key: str) -> str:
    value = json.loads(config.get_json(key))
    if isinstance(value, dict):  # a config file may give endpoints per mode: {router: [...], peer: [...]}
        value = value.get("router", [])
    return ", ".join(value) if isinstance(value, list) and value else "none"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    try:
        config = config_from_args(args)
        zconfig = config.zenoh()
        session = zenoh.open(zconfig)
    except (ValueError, FileNotFoundError) as exc:
        print(f"rise-router: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except zenoh.ZError as exc:
        text = zenoh_error_text(exc)
        busy = busy_zenoh_port(text, config.listen)
        print(f"rise-router: error: {busy or f'cannot start the router: {text}'}", file=sys.stderr)
        return EXIT_USAGE
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    listener = session.info.declare_transport_events_listener(_on_transport, history=True)
    log.info(
        "router %s listening on %s; connecting to %s",
        session.zid(),
        _endpoints(zconfig, "listen/endpoints"),
        _endpoints(zconfig, "connect/endpoints"),
    )
    try:
        stop.wait()
    finally:
        listener.undeclare()
        session.close()
        log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
