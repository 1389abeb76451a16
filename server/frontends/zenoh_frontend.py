"""The Zenoh front-end: a session of its own and the queryables of server/zenoh_server.py."""

from __future__ import annotations

import logging

import zenoh

from ...protocol.zenoh_config import zenoh_config
from ..config import ServeConfig
from ..service import InferenceService
from ..zenoh_server import ZenohServer
from .base import FrontEndError

log = logging.getLogger("rise_serve.server")


class ZenohFrontEnd:
    name = "zenoh"

    def __init__(self, service: InferenceService, config: ServeConfig):
        self.service, self.config = service, config
        self._session: zenoh.Session | None = None
        self._server: ZenohServer | None = None

    def start(self) -> None:
        c = self.config
        try:
            self._session = zenoh.open(
                zenoh_config(
                    c.zenoh_mode,
                    c.zenoh_listen,
                    c.zenoh_connect,
                    config_file=str(c.zenoh_config) if c.zenoh_config else None,
                )
            )
        except zenoh.ZError as exc:
            endpoints = ", ".join(c.zenoh_listen or c.zenoh_connect) or str(c.zenoh_config)
            raise FrontEndError(
                f"zenoh: cannot open a session on {endpoints} ({exc}); check --zenoh-listen / --zenoh-connect"
            ) from exc
        self._server = ZenohServer(self.service, self._session, c.prefix)
        log.info(
            "zenoh %s mode on %s, keys %s/{infer,metadata}, replica %s",
            c.zenoh_mode,
            ", ".join(c.zenoh_listen or c.zenoh_connect),
            c.prefix,
            self._server.replica_id,
        )

    def set_ready(self, ready: bool) -> None:
        if self._server is not None:
            self._server.set_ready(ready)  # the replica's liveliness token

    def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._session is not None:
            self._session.close()


def zenoh_frontend(config: ServeConfig, service: InferenceService) -> ZenohFrontEnd | None:
    return ZenohFrontEnd(service, config) if config.zenoh else None
