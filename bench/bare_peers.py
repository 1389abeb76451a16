"""The floors for transport overhead: a bare Zenoh queryable and a bare FastAPI/uvicorn endpoint.

    python bench/bare_peers.py zenoh tcp/127.0.0.1:7450     # replies REPLY_BYTES to any query on bare/echo
    python bench/bare_peers.py http 127.0.0.1:8050          # POST /echo: reads the body, replies REPLY_BYTES

Each receives the whole request (the queryable takes the payload's bytes, the endpoint awaits
the body, as any server must) and answers with a reply the size of an action chunk reply.
Run as separate processes, like rise-serve, with the same uvicorn loop and HTTP parser.

No `from __future__ import annotations` here: FastAPI resolves a route's annotations in the
module's globals, so a string "Request" naming the function-local import made `request` a
required query parameter, and the endpoint answered 422 without reading the body.
"""

import importlib.util
import signal
import socket
import sys
import threading

REPLY_BYTES = 1200  # about a chunk reply: 20x10 float32 actions, timings, ids
KEY = "bare/echo"


def zenoh_peer(endpoint: str) -> None:
    import zenoh

    from rise_serve.protocol.zenoh_config import zenoh_config

    reply = b"\0" * REPLY_BYTES
    session = zenoh.open(zenoh_config("peer", listen=[endpoint]))

    def answer(query: zenoh.Query) -> None:
        try:
            received = query.payload.to_bytes() if query.payload is not None else b""
            query.reply(KEY, reply[: max(1, min(REPLY_BYTES, len(received)))])
        finally:
            query.drop()

    queryable = session.declare_queryable(KEY, answer, complete=True)
    print("ready", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    queryable.undeclare()
    session.close()


def http_peer(address: str) -> None:
    import uvicorn
    from fastapi import FastAPI, Request
    from fastapi.responses import Response

    app = FastAPI()
    reply = b"\0" * REPLY_BYTES

    @app.post("/echo")
    async def echo(request: Request) -> Response:
        await request.body()
        return Response(reply, media_type="application/msgpack")

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "alive"}

    host, _, port = address.rpartition(":")

    def best(module: str) -> str:
        return module if importlib.util.find_spec(module) else "auto"

    # Hosted as rise-serve hosts its app (server/frontends/http_frontend.py): uvicorn.Server on a
    # thread over a socket bound beforehand. uvicorn.run on the main thread took 5.1-5.3 ms to
    # receive the 4.4 MB body here against 1.3-1.7 ms on a thread (scratch, same app, each in its
    # own process, 2026-12-24), so that floor would hide up to 4 ms of our own overhead.
    sock = socket.create_server((host, int(port)), backlog=2048)
    server = uvicorn.Server(
        uvicorn.Config(app, log_level="warning", loop=best("uvloop"), http=best("httptools"), ws="none")
    )
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]})
    thread.start()
    print("ready", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    server.should_exit = True
    thread.join(30)
    sock.close()


if __name__ == "__main__":
    kind, where = sys.argv[1], sys.argv[2]
    (zenoh_peer if kind == "zenoh" else http_peer)(where)
