"""rise-router as a real process: its command line, and queries routed through a two-router mesh."""

from __future__ import annotations

import subprocess
import sys
import time

import zenoh
from fleet_helpers import RouterProcess

from rise_serve.protocol.zenoh_config import zenoh_config

ROUTER = [sys.executable, "-m", "rise_serve.server.router"]


def test_help_explains_the_router():
    result = subprocess.run([*ROUTER, "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    for words in ("--listen", "--connect", "--config", "router mode", "tcp/0.0.0.0:7447", "SIGTERM"):
        assert words in result.stdout, words


def test_bad_arguments_are_refused_with_a_reason(tmp_path):
    cases = {
        ("--listen", "7447"): "PROTOCOL/ADDRESS",
        ("--config", str(tmp_path / "missing.json5")): "does not exist",
    }
    for args, reason in cases.items():
        result = subprocess.run([*ROUTER, *args], capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and reason in result.stderr, (args, result.stderr)


def test_queries_cross_a_two_router_mesh(tmp_path):
    first = RouterProcess(tmp_path).start()
    second = RouterProcess(tmp_path, "--connect", first.endpoint).start()
    server = zenoh.open(zenoh_config("client", connect=[first.endpoint]))
    robot = zenoh.open(zenoh_config("client", connect=[second.endpoint]))
    try:
        queryable = server.declare_queryable("rise/mesh/infer", lambda q: (q.reply("rise/mesh/infer", b"ok"), q.drop()))
        token = server.liveliness().declare_token("rise/mesh/alive/one")
        replies, alive = [], []
        for _ in range(50):  # the routers exchange declarations shortly after they connect
            replies = [r.ok.payload.to_bytes() for r in robot.get("rise/mesh/infer", timeout=2) if r.ok is not None]
            alive = [str(r.ok.key_expr) for r in robot.liveliness().get("rise/mesh/alive/*", timeout=2) if r.ok]
            if replies and alive:
                break
            time.sleep(0.1)
        assert replies == [b"ok"] and alive == ["rise/mesh/alive/one"]
        token.undeclare()
        queryable.undeclare()
    finally:
        robot.close()
        server.close()
        assert second.stop() == 0 and first.stop() == 0
    assert "connected router" in first.log(), first.log()
    assert "router stopped" in first.log()
