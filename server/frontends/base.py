"""What every front-end offers the server: a name, listen, start, readiness, stop.

A front-end turns one way of reaching the server (HTTP, Zenoh, openpi's WebSocket) into calls
on the shared `InferenceService`; admission, auth, validation, metrics and logs stay there.
rise-serve drives each one the same way:

    listen()           before the model loads: claim the address (server/listeners.py), so a
                       port that is taken fails in a second with one ListenError line
    start(service)     serve its requests, at once: until the model is loaded the service
                       answers them 'overloaded' ("starting"), never silence
    set_ready(True)    the model is warm: announce it (readiness, liveliness, accepting)
    set_ready(False)   draining: withdraw the announcement; admitted work still finishes
    unready_reason()   why robots cannot reach the server this way now (a Zenoh client cut off
                       from its router), or None; /readyz reports it
    stop()             after the engine has answered its admitted work (or after listen() alone,
                       when loading failed): close and release the address
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from ..service import InferenceService


class FrontEnd(Protocol):
    @property
    def name(self) -> str: ...

    def listen(self) -> None: ...

    def start(self, service: InferenceService) -> None: ...

    def set_ready(self, ready: bool) -> None: ...

    def unready_reason(self) -> str | None: ...

    def stop(self) -> None: ...
