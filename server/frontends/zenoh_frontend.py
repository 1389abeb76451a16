"""The Zenoh front-end: a session of its own and the queryables of server/zenoh_server.py."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from ..config import ServeConfig
from ..listeners import open_zenoh

if TYPE_CHECKING:
    import zenoh

    from ..service import InferenceService
    from ..zenoh_server import ZenohServer

log = logging.getLogger("rise_serve.server")


class ZenohFrontEnd:
    name = "zenoh"

    def __init__(self, config: ServeConfig):
        self.config = config
        self._session: zenoh.Session | None = None
        self._server: ZenohServer | None = None

    def listen(self) -> None:
        self._session = open_zenoh(self.config)  # listening (or connected to the router) from here on

    def start(self, service: InferenceService) -> None:
        from ..zenoh_server import ZenohServer

        assert self._session is not None, "listen() first"
        c = self.config
        self._server = ZenohServer(service, self._session, c.prefix)
        log.info(
            "zenoh %s mode on %s, keys %s/{infer,metadata}, replica %s",
            c.zenoh_mode or "the config file's",
            ", ".join(c.zenoh_listen or c.zenoh_connect) or f"the endpoints of {c.zenoh_config}",
            c.prefix,
            self._server.replica_id,
        )

    def set_ready(self, ready: bool) -> None:
        if self._server is not None:
            self._server.set_ready(ready)  # the replica's liveliness token

    def unready_reason(self) -> str | None:
        """In client mode every robot comes through the router: without a link to one, none can."""
        if self.config.zenoh_mode != "client" or self._session is None:
            return None
        if self._session.info.routers_zid():
            return None
        return f"cut off from the Zenoh router ({', '.join(self.config.zenoh_connect)}): robots cannot reach it"

    def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._session is not None:
            self._session.close()


def zenoh_frontend(config: ServeConfig) -> ZenohFrontEnd | None:
    return ZenohFrontEnd(config) if config.zenoh else None
