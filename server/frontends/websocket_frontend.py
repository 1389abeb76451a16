"""The WebSocket front-end, wire-compatible with openpi's policy server.

openpi's own client (`openpi_client.websocket_client_policy.WebsocketClientPolicy`) and the
tools built on it talk to rise-serve unmodified:

- one port carries `GET /healthz` (200 "OK" while ready, 503 while draining) and the WebSocket;
- it listens only once the model is warm, so a client that waits on 'connection refused'
  (as openpi's does) waits for the model, and a port that is taken fails before it loads;
- on connect the server sends the model's metadata (our `metadata` message) as the first frame;
- each binary frame is one observation in openpi's msgpack-numpy format (openpi_codec.py),
  mapped onto our request (openpi_mapping.py) and handed to the same InferenceService as HTTP
  and Zenoh; the answer is openpi's result dict with `actions`;
- an error is a text frame holding our structured error as JSON, which openpi's client raises
  as RuntimeError to its caller; the connection stays open for the next observation.

The access token travels as `Authorization: Api-Key <token>` (what openpi's `api_key=` sends)
or `Authorization: Bearer <token>`; a wrong or missing one is refused at the handshake (HTTP
401, the JSON error as body). Request ids are `ws<connection>-<n>`, in every log line.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import socket
import threading
from collections.abc import Coroutine
from concurrent.futures import Future
from http import HTTPStatus
from typing import Any, TypeVar
from urllib.parse import urlsplit

from websockets.asyncio.server import Request, Response, Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed

from ...protocol.wire import ErrorCode, ErrorReply, ProtocolError, decode_reply, encode_request
from ..authorization import header_token
from ..config import ServeConfig
from ..listeners import bind_tcp
from ..service import InferenceService, Outcome
from .openpi_codec import packb, unpackb
from .openpi_mapping import error_text, to_request, to_result

log = logging.getLogger("rise_serve.server")

TRANSPORT = "websocket"  # the metrics label
T = TypeVar("T")


def token_of(headers: Headers) -> str | None:
    """`Api-Key <token>` (openpi's client) or `Bearer <token>`; None without an Authorization header."""
    return header_token(headers.get("Authorization"), ("api-key", "bearer"))


class WebSocketFrontEnd:
    name = "websocket"

    def __init__(self, address: str, max_payload_bytes: int):
        self.address, self.max_payload_bytes = address, max_payload_bytes
        self.service: InferenceService  # from start()
        # made in start(): a front-end whose listen() failed is never stopped, and must hold nothing
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._server: Server | None = None
        self._ready = threading.Event()
        self._listening = False
        self._connections = itertools.count(1)

    # ------------------------------------------------------------ lifecycle (server's thread)
    def listen(self) -> None:
        # bound, not listening: connections are refused until the model is warm, as openpi's server does
        self._sock = bind_tcp(self.address, "the WebSocket", "--websocket", listening=False)
        self._sock.setblocking(False)

    def start(self, service: InferenceService) -> None:
        assert self._sock is not None, "listen() first"
        self.service = service
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="rise-websocket", daemon=True)
        self._thread.start()
        self._server = self._run(self._open(self._sock))
        host, port = self._sock.getsockname()[:2]
        log.info("websocket (openpi) on ws://%s:%d, listening once the model is ready", host, port)

    def set_ready(self, ready: bool) -> None:
        if not ready:
            self._ready.clear()  # new handshakes and /healthz get 503; open connections finish
            return
        self._ready.set()
        if not self._listening and self._server is not None:
            self._run(self._server.start_serving())
            self._listening = True

    def unready_reason(self) -> str | None:
        return None  # a listener: reachable while it runs

    def stop(self) -> None:
        if self._server is not None:
            self._run(self._close(self._server))
        if self._loop is not None and self._thread is not None:
            if self._thread.is_alive():
                self._loop.call_soon_threadsafe(self._loop.stop)
                self._thread.join(5)
            if not self._thread.is_alive():
                self._loop.close()
        if self._sock is not None:
            self._sock.close()  # already closed with the server when it started; a no-op then

    def _run(self, coroutine: Coroutine[Any, Any, T]) -> T:
        assert self._loop is not None, "start() first"
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result()

    async def _open(self, sock: Any) -> Server:
        return await serve(
            self._session,
            sock=sock,
            start_serving=False,
            process_request=self._handshake,
            compression=None,  # frames are mostly raw image bytes, as with openpi
            # above the payload limit a frame still gets its structured 'payload_too_large';
            # far above it the connection is closed (1009) before the frame is buffered
            max_size=2 * self.max_payload_bytes,
        )

    @staticmethod
    async def _close(server: Server) -> None:
        server.close()  # open connections close with 1001 (going away)
        await server.wait_closed()

    # ------------------------------------------------------------ connections (the loop's thread)
    def _handshake(self, connection: ServerConnection, request: Request) -> Response | None:
        if urlsplit(request.path).path == "/healthz":
            if self._ready.is_set():
                return connection.respond(HTTPStatus.OK, "OK\n")
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "draining\n")
        if not self._ready.is_set():
            return self._refuse(connection, ErrorCode.OVERLOADED, "server is draining; connect to another replica")
        token = token_of(request.headers)
        if not self.service.authorized(token):
            hint = "pass api_key=<token> to WebsocketClientPolicy, or send 'Authorization: Bearer <token>'"
            reason = f"missing access token: {hint}" if token is None else "wrong access token"
            return self._refuse(connection, ErrorCode.UNAUTHORIZED, reason)
        return None

    def _refuse(self, connection: ServerConnection, code: ErrorCode, reason: str) -> Response:
        """An HTTP answer to the handshake: the status of `code`, our error as JSON (logged and counted)."""
        refused = decode_reply(self.service.refuse(ProtocolError(code, reason), TRANSPORT).body)
        assert isinstance(refused, ErrorReply)  # refuse() makes nothing else
        return connection.respond(HTTPStatus(code.http_status), error_text(refused) + "\n")

    async def _session(self, connection: ServerConnection) -> None:
        number = next(self._connections)
        robot_id = f"openpi-{number}"
        token = token_of(connection.request.headers) if connection.request is not None else None
        log.info("websocket connection %d from %s opened (robot %s)", number, connection.remote_address, robot_id)
        answered, ending = 0, "closed"
        try:
            await connection.send(self.service.metadata_body(token).body)  # openpi's first frame
            async for frame in connection:
                await connection.send(await self._answer(frame, token, f"ws{number}-{answered}", robot_id))
                answered += 1
        except ConnectionClosed as closed:
            ending = f"ended ({closed})"
        log.info("websocket connection %d %s after %d request(s)", number, ending, answered)

    async def _answer(self, frame: str | bytes, token: str | None, request_id: str, robot_id: str) -> str | bytes:
        if isinstance(frame, str):
            message = "send observations as binary msgpack frames (openpi_client.msgpack_numpy), not text"
            return _frame(self.service.refuse(ProtocolError(ErrorCode.BAD_REQUEST, message, request_id), TRANSPORT))
        if len(frame) > self.service.max_payload_bytes:
            return _frame(self.service.too_large(TRANSPORT, len(frame)))
        # unpacking, mapping and re-encoding copy megabytes: off the loop, which serves every connection
        pending = await asyncio.to_thread(self._submit, frame, token, request_id, robot_id)
        return _frame(await asyncio.wrap_future(pending))

    def _submit(self, frame: bytes, token: str | None, request_id: str, robot_id: str) -> Future[Outcome]:
        try:
            request = to_request(unpackb(frame), request_id, robot_id)
        except ProtocolError as err:
            err.request_id = err.request_id or request_id
            done: Future[Outcome] = Future()
            done.set_result(self.service.refuse(err, TRANSPORT, robot_id))
            return done
        # the service checks and counts every request the same way, whichever front-end it came by
        return self.service.infer(encode_request(request), token, TRANSPORT)


def _frame(outcome: Outcome) -> str | bytes:
    """An openpi result frame for a chunk, a text frame (our JSON error) for an error."""
    reply = decode_reply(outcome.body)
    return error_text(reply) if isinstance(reply, ErrorReply) else packb(to_result(reply))


def websocket_frontend(config: ServeConfig) -> WebSocketFrontEnd | None:
    if config.websocket is None:
        return None
    return WebSocketFrontEnd(config.websocket, config.max_payload_bytes)
